// Internal: ray casting of a time-varying height field z = G(x, y, t) over a rectangular domain of
// a scene plane. A triangle mesh of the domain (cell size `cell`) is rasterised with a z-buffer for
// visibility and a start value; Newton steps along each pixel ray then reach the analytic surface.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"

namespace nrslam::sim::detail {

class HeightField {
 public:
  virtual ~HeightField() = default;
  // Height at (x, y) and time t, metres; its gradient in *gx, *gy.
  virtual double Height(double x, double y, double t, double* gx, double* gy) const = 0;
};

struct Domain {
  double x0 = 0, x1 = 0, y0 = 0, y1 = 0;  // metres
  double cell = 0.0004;                   // mesh cell, metres
  int nx() const { return static_cast<int>((x1 - x0) / cell + 0.5); }
  int ny() const { return static_cast<int>((y1 - y0) / cell + 0.5); }
};

struct View {
  CameraIntrinsics K;
  Eigen::Matrix3d R_scene_camera = Eigen::Matrix3d::Identity();
  Eigen::Vector3d c_scene = Eigen::Vector3d::Zero();  // camera centre in the scene frame
};

struct Hits {
  int width = 0, height = 0;
  std::vector<double> depth;      // z along the optical axis, metres; 0 = no surface
  std::vector<double> sx, sy;     // scene-plane coordinates of the surface point
  std::vector<Eigen::Vector3d> normal;  // unit scene-frame normal (towards +z)
  std::vector<Eigen::Vector3d> point;   // scene-frame point
  std::vector<double> zbuf;  // scratch z-buffer; keeping a Hits between calls avoids reallocation
  bool valid(int i) const { return depth[static_cast<std::size_t>(i)] > 0; }
};

// Casts every pixel of `view` at time t.
void CastHeightField(const Context& ctx, const HeightField& field, const Domain& domain, double t, const View& view,
                     Hits* hits);

// Look-at rotation: camera z towards `target`, camera y close to `down`.
Eigen::Matrix3d LookAt(const Eigen::Vector3d& eye, const Eigen::Vector3d& target, const Eigen::Vector3d& down);

// Counter-based random numbers (deterministic whatever the thread schedule).
std::uint64_t Hash64(std::uint64_t a, std::uint64_t b, std::uint64_t c, std::uint64_t d);
double Uniform01(std::uint64_t h);  // in (0, 1)
// Zero mean, unit variance, approximately Gaussian (Irwin-Hall of 4 uniforms).
double Gaussian(std::uint64_t a, std::uint64_t b, std::uint64_t c, std::uint64_t d);

}  // namespace nrslam::sim::detail
