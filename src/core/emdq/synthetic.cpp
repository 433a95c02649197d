#include "nrslam/emdq/synthetic.hpp"

#include <Eigen/Geometry>
#include <cmath>
#include <random>

namespace nrslam {

SyntheticMatchOptions SyntheticMatchOptions3D() {
  SyntheticMatchOptions o;
  o.width = 0.2;
  o.height = 0.15;
  o.depth = 0.5;
  o.noise = 0.0005;
  o.warp_amplitude = 0.005;
  o.warp_wavelength = 0.1;
  o.min_outlier_error = 0.02;
  return o;
}

Eigen::Vector3d SyntheticWarp(const SyntheticMatchOptions& o, int dims, const Eigen::Vector3d& x2) {
  const double k = 2 * M_PI / o.warp_wavelength;
  const double th = o.rotation_deg * M_PI / 180.0;
  const Eigen::Vector3d c(o.width / 2, o.height / 2, dims == 3 ? o.depth : 0.0);
  Eigen::Matrix3d R;
  if (dims == 2)
    R = Eigen::AngleAxisd(th, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  else
    R = Eigen::AngleAxisd(th, Eigen::Vector3d(0.3, -0.5, 1.0).normalized()).toRotationMatrix();
  Eigen::Vector3d y = c + o.scale * R * (x2 - c);
  const double a = o.warp_amplitude;
  y.x() += a * std::sin(k * x2.y() + 0.3);
  y.y() += a * std::sin(k * x2.x() + 1.1);
  if (dims == 3) {
    y.z() += a * std::sin(k * (x2.x() + x2.y()));
    y += Eigen::Vector3d(0.01, -0.005, 0.003);
  } else {
    y += Eigen::Vector3d(10, -5, 0);
  }
  return y;
}

SyntheticMatches MakeSyntheticMatches(const SyntheticMatchOptions& o, int dims) {
  std::mt19937_64 rng(o.seed);
  std::uniform_real_distribution<double> ux(0, o.width), uy(0, o.height), u01(0, 1);
  std::normal_distribution<double> nz(0, o.noise);
  const int n = o.num_matches;
  const int n_out = static_cast<int>(std::lround(o.outlier_ratio * n));
  SyntheticMatches m;
  m.x1.resize(n);
  m.x2.resize(n);
  m.inlier.assign(n, 0);
  auto surface = [&](double x, double y) {
    if (dims == 2) return Eigen::Vector3d(x, y, 0);
    return Eigen::Vector3d(x, y, o.depth + 0.1 * o.width * std::sin(6 * x / o.width) * std::cos(5 * y / o.height));
  };
  // Outlier positions are spread over the first n_out slots then shuffled with the inliers.
  std::vector<int> order(n);
  for (int i = 0; i < n; ++i) order[i] = i;
  for (int i = n; i > 1; --i) std::swap(order[i - 1], order[static_cast<int>(rng() % static_cast<std::uint64_t>(i))]);
  for (int s = 0; s < n; ++s) {
    const int i = order[s];
    const Eigen::Vector3d x2 = surface(ux(rng), uy(rng));
    const Eigen::Vector3d f = SyntheticWarp(o, dims, x2);
    m.x2[i] = x2;
    if (s >= n_out) {
      Eigen::Vector3d e(nz(rng), nz(rng), dims == 3 ? nz(rng) : 0.0);
      m.x1[i] = f + e;
      m.inlier[i] = 1;
    } else {
      Eigen::Vector3d y;
      int guard = 0;
      do {
        // Uniform over the warped frame's bounding region (slightly larger than the frame).
        y = surface(-0.1 * o.width + 1.2 * o.width * u01(rng), -0.1 * o.height + 1.2 * o.height * u01(rng));
        if (dims == 3) y = SyntheticWarp(o, dims, y);
      } while ((y - f).norm() < o.min_outlier_error && ++guard < 1000);
      m.x1[i] = y;
    }
  }
  return m;
}

}  // namespace nrslam
