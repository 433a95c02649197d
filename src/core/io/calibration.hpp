// Internal: calibration files (OpenCV FileStorage YAML/XML/JSON) and stereo rectification.
#pragma once

#include <optional>
#include <opencv2/core/mat.hpp>
#include <string>

#include "nrslam/core/camera.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::io {

// Full (unrectified) stereo calibration; T in metres after loading.
struct FullStereoCalibration {
  cv::Mat K1, D1, K2, D2, R, T;  // CV_64F; T 3x1
};

struct CalibrationFile {
  std::string path;
  int width = 0, height = 0;  // 0 when the file does not say
  std::optional<CameraIntrinsics> rectified;  // fx fy cx cy
  std::optional<double> baseline;             // metres
  std::optional<FullStereoCalibration> full;
  std::optional<double> depth_scale;
};

// Reads the keys of docs/sequence_format.md. `default_translation_scale` converts T and baseline
// to metres unless the file has `translation_unit` ("m" or "mm"). Errors name the file and key.
Expected<CalibrationFile> LoadCalibration(const std::string& path, double default_translation_scale = 1.0);

// Rectification maps computed once (cv::stereoRectify alpha = 0, CALIB_ZERO_DISPARITY).
struct StereoRectifier {
  StereoRig rig;  // rectified
  cv::Mat map1x, map1y, map2x, map2y;
  void Apply(const cv::Mat& left_raw, const cv::Mat& right_raw, cv::Mat* left, cv::Mat* right) const;
};

Expected<StereoRectifier> MakeRectifier(const FullStereoCalibration& c, int width, int height,
                                        const std::string& calibration_path);

// A stereo rig from a calibration file with rectified fx fy cx cy + baseline.
Expected<StereoRig> RectifiedRig(const CalibrationFile& c, int width, int height);

}  // namespace nrslam::io
