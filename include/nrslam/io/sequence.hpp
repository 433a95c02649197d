// nrslam: recorded sequences, frame by frame.
//
// The nrslam sequence format (docs/sequence_format.md) is a folder with
//   calibration.yaml           OpenCV FileStorage: image_width, image_height and either rectified
//                              fx fy cx cy (pixels) + baseline (metres), or full K1 D1 K2 D2 R T
//                              (T in metres, x_right = R x_left + T; M1/M2 accepted for K1/K2;
//                              optional translation_unit "m" or "mm"); RGB-D: fx fy cx cy +
//                              depth_scale (metres per unit). Full calibrations are rectified on
//                              load (cv::stereoRectify, alpha = 0).
//   left/NNNNNN.png, right/NNNNNN.png      stereo, numbered from 000000
//   color/NNNNNN.png, depth/NNNNNN.png     RGB-D (depth uint16)
//   thermal/NNNNNN.tiff        optional, float32 degrees Celsius registered to the depth image
//   timestamps.txt             optional, one time in seconds per line, one line per frame
//                              (without it frame i has time i / 30 s)
//   gt/depth/NNNNNN.tiff       optional, float32 z-depth (metres) of the left/colour image, 0 = none
//   gt/canonical/NNNNNN.tiff   optional, float32 3-channel canonical (frame-0 configuration) world
//                              coordinates (metres) of the surface point seen at each left/colour
//                              pixel; (0,0,0) = none
//   gt/canonical_right/NNNNNN.tiff  optional, the same for the right image
//   gt/temperature/NNNNNN.tiff optional, float32 true surface temperature (deg C) per colour pixel
//   gt/poses.txt               optional, TUM lines of T_world_camera (world = left camera at frame 0)
//   gt/canonical_surface.ply   optional, dense points on the seen true surface, canonical frame-0
//                              configuration, world frame, metres (casting: `temperature` property)
// Frames are numbered from 000000 without gaps; every channel present has one file per frame;
// TIFFs are float32, LZW-compressed (lossless). Readers ignore files and folders they do not know.
#pragma once

#include <memory>
#include <optional>
#include <opencv2/core/mat.hpp>
#include <string>
#include <vector>

#include "nrslam/core/camera.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam::io {

enum class SequenceKind { kStereo, kRgbd };

enum class SequenceFormat {
  kAuto,         // detect from the folder / file
  kNrslam,       // the format above
  kScared,       // raw SCARED-style stereo: left_image/, right_image/ + full calibration; rectified on load
  kImageFolders, // two image folders + a calibration file
  kSideBySide,   // one video (or image) file per frame pair, left half | right half
  kTum,          // TUM RGB-D: rgb/, depth/ (+ rgb.txt/depth.txt or associations), depth scale 5000
  kRedwood,      // Redwood / Open3D: color/, depth/ (millimetres), optional camera json and .log trajectory
};
NRSLAM_EXPORT std::string_view ToString(SequenceFormat f);
NRSLAM_EXPORT Expected<SequenceFormat> ParseSequenceFormat(std::string_view text);

// One frame. Stereo: left/right (CV_8UC3 BGR, rectified). RGB-D: color (CV_8UC3 BGR) and depth
// (CV_32FC1 metres, 0 = none). Empty Mats for what the sequence does not have.
struct Frame {
  int index = 0;
  double timestamp = 0;  // seconds (from timestamps.txt, else index / nominal rate)
  cv::Mat left, right;
  cv::Mat color, depth;
  cv::Mat thermal;       // CV_32FC1 deg C
  // Ground truth, when the sequence has gt/.
  cv::Mat gt_depth;              // CV_32FC1 metres
  cv::Mat gt_canonical;          // CV_32FC3
  cv::Mat gt_canonical_right;    // CV_32FC3
  cv::Mat gt_temperature;        // CV_32FC1
  std::optional<SE3> gt_T_world_camera;
};

struct SequenceInfo {
  SequenceKind kind = SequenceKind::kStereo;
  SequenceFormat format = SequenceFormat::kNrslam;
  std::string path;
  int num_frames = 0;
  int width = 0, height = 0;
  StereoRig rig;                 // stereo: rectified rig (after rectification for raw inputs)
  CameraIntrinsics intrinsics;   // RGB-D: the depth/colour camera
  double depth_scale = 0;        // RGB-D: metres per stored depth unit
  bool has_ground_truth = false;
  bool has_thermal = false;
};

class NRSLAM_EXPORT SequenceReader {
 public:
  virtual ~SequenceReader() = default;
  virtual const SequenceInfo& info() const = 0;
  // Reads frame `index` (0-based) from disk; nothing is cached beyond the current frame.
  virtual Expected<Frame> Read(int index) = 0;
  // gt/canonical_surface.ply when present.
  virtual Expected<PointCloud> ReadCanonicalSurface() const;
};

// Opens `path` (a folder, or a video file for side-by-side). `calibration` names a calibration
// file for formats that need one outside the folder (image folders, side-by-side video).
NRSLAM_EXPORT Expected<std::unique_ptr<SequenceReader>> OpenSequence(const std::string& path,
                                                                     SequenceFormat format = SequenceFormat::kAuto,
                                                                     const std::string& calibration = "");

// Writes a sequence in the nrslam format, frame by frame.
class NRSLAM_EXPORT SequenceWriter {
 public:
  // Creates `dir` (and subfolders) and writes calibration.yaml. Stereo writes the rectified rig;
  // RGB-D writes intrinsics + depth_scale.
  static Expected<SequenceWriter> CreateStereo(const std::string& dir, const StereoRig& rig);
  static Expected<SequenceWriter> CreateRgbd(const std::string& dir, const CameraIntrinsics& intrinsics,
                                             double depth_scale);
  SequenceWriter(SequenceWriter&&) noexcept;
  SequenceWriter& operator=(SequenceWriter&&) noexcept;
  ~SequenceWriter();

  // Writes frame.index's images (and whatever GT the frame holds); appends the timestamp and the
  // GT pose. Frames must be written in order 0, 1, 2, ...  RGB-D depth (CV_32FC1 metres) is stored
  // as uint16 with depth_scale.
  Status Write(const Frame& frame);
  // Writes gt/canonical_surface.ply.
  Status WriteCanonicalSurface(const PointCloud& surface);
  // Flushes timestamps.txt and gt/poses.txt. Called by the destructor too.
  Status Close();

 private:
  SequenceWriter();
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam::io
