// Synthetic scenes with analytic ground truth for the non-rigid tracker tests (host and CUDA).
#pragma once

#include <Eigen/Geometry>
#include <cmath>
#include <vector>

#include "nrslam/nrslam.hpp"

namespace nrslam::test {

// A bumpy surface seen by the camera: z = h(x, y) in the camera frame.
struct BumpySurface {
  double z0 = 0.5, a = 0.012, lx = 0.025, ly = 0.02, curv = 1.0;
  double h(double x, double y) const { return z0 + a * std::sin(x / lx) * std::cos(y / ly) + 0.5 * curv * (x * x + y * y); }
  Eigen::Vector3d normal(double x, double y) const {
    const double hx = a / lx * std::cos(x / lx) * std::cos(y / ly) + curv * x;
    const double hy = -a / ly * std::sin(x / lx) * std::sin(y / ly) + curv * y;
    return Eigen::Vector3d(hx, hy, -1.0).normalized();  // facing the camera
  }
  // Depth map by a fixed-point solve of z = h(z dx, z dy) per pixel (0 outside |x|,|y| < half).
  std::vector<float> Render(const CameraIntrinsics& K, double half = 0.08) const {
    std::vector<float> d(static_cast<std::size_t>(K.width) * K.height, 0.f);
    for (int v = 0; v < K.height; ++v)
      for (int u = 0; u < K.width; ++u) {
        const double dx = (u - K.cx) / K.fx, dy = (v - K.cy) / K.fy;
        double z = z0;
        for (int it = 0; it < 40; ++it) z = h(z * dx, z * dy);
        if (std::abs(z * dx) < half && std::abs(z * dy) < half) d[static_cast<std::size_t>(v) * K.width + u] = static_cast<float>(z);
      }
    return d;
  }
  // Surface samples on a regular x-y grid (camera frame) with normals.
  void Sample(int n, double half, std::vector<Eigen::Vector3f>* p, std::vector<Eigen::Vector3f>* nrm) const {
    p->clear();
    nrm->clear();
    for (int j = 0; j < n; ++j)
      for (int i = 0; i < n; ++i) {
        const double x = -half + 2 * half * (i + 0.5) / n, y = -half + 2 * half * (j + 0.5) / n;
        p->emplace_back(static_cast<float>(x), static_cast<float>(y), static_cast<float>(h(x, y)));
        nrm->push_back(normal(x, y).cast<float>());
      }
  }
};

inline CameraIntrinsics SmallCamera(int w = 160, int h = 120) {
  CameraIntrinsics K;
  K.width = w;
  K.height = h;
  K.fx = K.fy = 0.9 * w;
  K.cx = (w - 1) / 2.0;
  K.cy = (h - 1) / 2.0;
  return K;
}

inline std::span<const Float3> AsF3(const std::vector<Eigen::Vector3f>& v) {
  return {reinterpret_cast<const Float3*>(v.data()), v.size()};
}

// A smooth deformation (metres) of amplitude ~amp over length l.
struct SmoothDeformation {
  double amp = 0.002, l = 0.04;
  Eigen::Vector3d d(const Eigen::Vector3d& x) const {
    return amp * Eigen::Vector3d(std::sin(x.x() / l) * 0.8, std::cos(x.y() / l) - 1.0 + 0.3 * std::sin(x.x() / l),
                                 std::sin(x.x() / l) * std::cos(x.y() / l));
  }
  Eigen::Vector3d operator()(const Eigen::Vector3d& x) const { return x + d(x); }
  // Normal of the deformed image of a surface with normal n at x (by the Jacobian's cofactor).
  Eigen::Vector3d normal(const Eigen::Vector3d& x, const Eigen::Vector3d& n) const {
    Eigen::Matrix3d J;
    const double e = 1e-6;
    for (int k = 0; k < 3; ++k) {
      Eigen::Vector3d dx = Eigen::Vector3d::Zero();
      dx[k] = e;
      J.col(k) = ((*this)(x + dx) - (*this)(x - dx)) / (2 * e);
    }
    return (J.inverse().transpose() * n).normalized();
  }
};

}  // namespace nrslam::test
