// nrslam: a synthetic stereo tissue scene with exact ground truth.
//
// The scene is a smooth, glossy, textured surface (default 80 x 60 mm) seen by a rectified stereo
// rig (laparoscope-like). Geometry is a height field over a scene plane: a surface point with scene
// coordinates (x, y) sits at height z = h0(x, y) + d(x, y, t), where h0 is the canonical (t = 0)
// shape and d the deformation (breathing, heartbeat, tool indentation; all zero at t = 0). The
// deformation moves every point along the scene's height axis only, so the canonical point seen by
// a pixel is (x, y, h0(x, y)) exactly, and DeformedPosition() is exact for any canonical point.
// Every pixel is ray cast against the analytic surface (a rasterised mesh gives the start, Newton
// steps along the pixel ray reach the true surface), so GT depth and canonical coordinates are exact
// up to floating point.
//
// Frames: world = left camera at frame 0; T_world_camera is the left camera's camera-to-world pose;
// canonical coordinates are frame-0 world coordinates, metres. See docs/simulator.md.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <memory>
#include <string>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/sim/common.hpp"

namespace nrslam::sim {

// Defaults are the difficulty floors of docs/simulator.md (at least this hard).
struct NRSLAM_EXPORT TissueSceneOptions {
  // Image size, pixels. >= 16.
  int width = 640;
  int height = 480;
  // Focal length (fx = fy), pixels; principal point at the image centre. > 0.
  double focal_px = 500.0;
  // Stereo baseline, metres. In (0, 0.05].
  double baseline_m = 0.005;
  // Frame rate, frames per second (frame i is at t = i / fps). > 0.
  double fps = 30.0;
  // Seed of the texture, the noise and the vessel network.
  std::uint64_t seed = 1;

  // Surface extent, metres. > 0.
  double surface_width_m = 0.080;
  double surface_height_m = 0.060;
  // Albedo from this image file (any format OpenCV reads), stretched over the surface; empty = the
  // procedural tissue texture (colour variation, branching vessels, fine detail).
  std::string texture_path;

  // Breathing: a broad dome (sigma 30 mm) rising and falling, amplitude at its centre, metres;
  // frequency in Hz. Amplitude in [0, 0.02].
  bool breathing = true;
  double breathing_amplitude_m = 0.003;
  double breathing_frequency_hz = 0.25;
  // Heartbeat: a local pulse (sigma heartbeat_sigma_m) with a sharp periodic profile.
  bool heartbeat = false;
  double heartbeat_amplitude_m = 0.0015;
  double heartbeat_frequency_hz = 1.2;
  double heartbeat_sigma_m = 0.008;
  // Tool indentation: a Gaussian push into the surface (away from the camera) of tool_depth_m at its
  // deepest, footprint sigma tool_sigma_m, pushed in and released with period tool_period_s.
  bool tool = false;
  double tool_depth_m = 0.008;
  double tool_sigma_m = 0.005;
  double tool_period_s = 4.0;

  // Camera motion.
  Trajectory trajectory = Trajectory::kScan;
  // Camera height above the surface's mean plane, metres. In [0.03, 0.2].
  double camera_distance_m = 0.055;
  // Camera speed for scan and orbit, metres per frame. >= 0.
  double camera_speed_m_per_frame = 0.0004;
  // Hover tremor amplitude, metres. >= 0 (0 = a static camera).
  double hover_tremor_m = 0.0003;

  // Imaging. Sensor noise sigma in grey levels (>= 0); specular strength (>= 0) and Blinn-Phong
  // exponent (> 0); vignetting: brightness falls by this fraction at the image corners ([0, 1)).
  double noise_sigma = 2.5;
  double specular_strength = 0.9;
  double shininess = 40.0;
  double vignetting = 0.35;
  // Motion blur: colour averaged over this many instants spread over exposure_s around the frame
  // time (1 = no blur; ground truth is always at the frame time). In [1, 32].
  int motion_blur_samples = 1;
  double exposure_s = 1.0 / 60.0;

  // Names the first bad field.
  Status Validate() const;
};

class NRSLAM_EXPORT TissueScene {
 public:
  // Validates the options, builds the texture (or loads texture_path: a missing or unreadable file
  // is an error naming it). CPU work runs in ctx's thread arena.
  static Expected<TissueScene> Create(const Context& ctx, const TissueSceneOptions& options);

  TissueScene(TissueScene&&) noexcept;
  TissueScene& operator=(TissueScene&&) noexcept;
  ~TissueScene();

  const TissueSceneOptions& options() const;
  const StereoRig& rig() const;
  double FrameTime(int index) const;  // seconds
  // Left camera-to-world pose at time t (world = left camera at frame 0).
  SE3 T_world_camera(double t) const;
  // True world position at time t of a canonical (frame-0 world) point.
  Eigen::Vector3d DeformedPosition(const Eigen::Vector3d& canonical, double t) const;
  // The canonical (frame-0 world) surface point above scene-plane coordinates (x, y), metres, whose
  // origin is the surface centre; nullopt-like: false when outside the surface.
  bool CanonicalPointAt(double x, double y, Eigen::Vector3d* canonical) const;

  // Renders frame `index` (>= 0): left/right BGR images, gt_depth, gt_canonical (left and right),
  // gt_T_world_camera, timestamp. Marks what both cameras saw for CanonicalSurface().
  Expected<io::Frame> Render(int index, RenderStats* stats = nullptr);
  // Dense points of the canonical surface on every 0.4 mm mesh cell seen so far by either camera
  // (3 x 3 per cell: 0.133 mm apart in the scene plane, <= 0.2 mm along the surface for slopes up
  // to 1.1), frame-0 world frame, metres, with normals and albedo colours.
  PointCloud CanonicalSurface() const;

 private:
  TissueScene();
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam::sim
