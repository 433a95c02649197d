// nrslam: a synthetic RGB-D casting scene: a viscous melt poured into an open mould, with a
// ground-truth surface temperature field, a registered thermal image and a structured-light-like
// depth sensor.
//
// Geometry is a height field over the mould plane (metres, origin at the mould centre): the mould
// B(x, y) (floor at 0, walls sloping up to a rim) and the melt top
//   f(x, y, t) = L(t) + M(t) exp(-r^2 / (2 s(t)^2)),   r = |(x, y) - pour point|,
// with a rising level L(t) (volume poured at a constant rate), a mound M(t) that builds up under
// the stream and a spreading width s(t) = s0 + k sqrt(t) (viscous spreading). f increases with t at
// every point (the melt only grows). The visible surface is the smooth maximum of B and f (0.3 mm
// blend). Surface material at (x, y) is melt where f >= B.
//
// Temperature (deg C): the mould stays at ambient. Melt surface material cools by Newton's law
//   T = T_amb + (T_pour - T_amb) exp(-age / tau),   age = min(r / u_flow, t),
// i.e. the material at distance r from the stream left it r / u_flow ago (and no earlier than the
// start of pouring): hottest under the stream, cooler towards the walls; early on all of it cools
// with time, later the field is steady where fresh melt keeps flowing in.
//
// Ground truth (see docs/simulator.md): gt depth, gt temperature per pixel, poses; canonical
// coordinates here are the *last-frame* configuration (the surface does not exist at frame 0):
// the point (x, y, G(x, y, t_last)) in world coordinates (world = camera at frame 0).
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <memory>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/sim/common.hpp"

namespace nrslam::sim {

struct NRSLAM_EXPORT CastingSceneOptions {
  // Colour/depth image size, pixels (>= 16), focal length, pixels (> 0), frame rate (> 0).
  int width = 640;
  int height = 480;
  double focal_px = 525.0;
  double fps = 30.0;
  std::uint64_t seed = 1;
  // Depth stored in the sequence as uint16 units of this many metres. > 0.
  double depth_scale = 0.0002;

  // Mould inner size and depth, metres (> 0).
  double mould_width_m = 0.10;
  double mould_length_m = 0.08;
  double mould_depth_m = 0.03;
  // Time to fill the mould to fill_fraction of its depth, seconds (> 0); fraction in (0, 0.95].
  double fill_time_s = 10.0;
  double fill_fraction = 0.8;

  // Temperatures, deg C: pour > ambient. Cooling time constant tau (s, > 0), flow speed (m/s, > 0).
  double pour_temperature_c = 700.0;
  double ambient_temperature_c = 25.0;
  double cooling_tau_s = 15.0;
  double flow_speed_m_per_s = 0.01;

  // Camera: distance from the mould centre (metres, in [0.2, 2]), elevation tilt (radians from
  // vertical, in [0, 1.2]); trajectory hover (static but for tremor), orbit or scan.
  double camera_distance_m = 0.28;
  double camera_tilt_rad = 0.45;
  Trajectory trajectory = Trajectory::kHover;
  double camera_speed_m_per_frame = 0.0005;
  double hover_tremor_m = 0.0005;

  // Sensor: depth noise sigma = depth_noise_per_m2 * z^2 (metres; 0.0025 gives 0.2 mm at 0.28 m),
  // random dropout blobs (fraction of pixels, [0, 0.5)), holes where the surface is seen at more
  // than max_view_angle_rad from its normal, on specular highlights and at depth edges. Thermal
  // noise sigma (deg C), colour noise sigma (grey levels), all >= 0.
  double depth_noise_per_m2 = 0.0025;
  double dropout_fraction = 0.02;
  double max_view_angle_rad = 1.3;
  double thermal_noise_c = 2.0;
  double noise_sigma = 2.5;

  Status Validate() const;
};

class NRSLAM_EXPORT CastingScene {
 public:
  // `last_frame` fixes the canonical (last-frame) configuration; >= 0.
  static Expected<CastingScene> Create(const Context& ctx, const CastingSceneOptions& options, int last_frame);

  CastingScene(CastingScene&&) noexcept;
  CastingScene& operator=(CastingScene&&) noexcept;
  ~CastingScene();

  const CastingSceneOptions& options() const;
  const CameraIntrinsics& intrinsics() const;
  double FrameTime(int index) const;
  SE3 T_world_camera(double t) const;
  // The surface point at time t above the mould-plane position of a canonical point.
  Eigen::Vector3d DeformedPosition(const Eigen::Vector3d& canonical, double t) const;
  // True surface temperature (deg C) at time t of the surface point above a canonical point.
  double Temperature(const Eigen::Vector3d& canonical, double t) const;

  // color (BGR), depth (CV_32F metres, noisy, with holes; 0 = none), thermal (CV_32F deg C, noisy),
  // gt_depth, gt_canonical, gt_temperature, gt_T_world_camera, timestamp.
  Expected<io::Frame> Render(int index, RenderStats* stats = nullptr);
  // Points (at most 0.18 mm apart along the surface) on every 0.8 mm mesh cell seen so far, at the last-frame
  // configuration, with normals, colours and a "temperature" scalar at the last frame.
  PointCloud CanonicalSurface() const;

 private:
  CastingScene();
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam::sim
