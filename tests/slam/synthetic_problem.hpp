// Test helper: synthetic graph-refinement problems with known ground truth.
#pragma once

#include <Eigen/Geometry>
#include <random>

#include "slam/refine_problem.hpp"

namespace nrslam::test {

struct SyntheticRefine {
  slam::RefineProblem problem;
  slam::RefineState truth, init;
  std::vector<Eigen::Vector3d> node_positions;  // canonical, per node
};

// A nx x ny node grid (spacing h) on the plane z = 0.06 in world, smooth GT displacements, a GT
// camera pose, m matches each on the 4 nodes of its cell (bilinear weights), observation noise
// sigma and a share of gross outliers. The initial state perturbs the GT pose and displacements.
inline SyntheticRefine MakeSyntheticRefine(int nx, int ny, double h, int m, double noise, double outliers,
                                           std::uint64_t seed) {
  SyntheticRefine s;
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> g(0, 1);
  std::uniform_real_distribution<double> u(0, 1);
  auto& p = s.problem;
  p.num_nodes = nx * ny;
  auto node = [&](int i, int j) { return j * nx + i; };
  auto pos = [&](int i, int j) { return Eigen::Vector3d(i * h, j * h, 0.06); };
  s.truth.d.resize(p.num_nodes);
  s.node_positions.resize(p.num_nodes);
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i) {
      const Eigen::Vector3d x = pos(i, j);
      s.node_positions[node(i, j)] = x;
      const double dz = 0.002 * std::sin(x.x() / 0.03) * std::cos(x.y() / 0.025);
      const double dx = 0.0005 * std::cos(x.y() / 0.02);
      s.truth.d[node(i, j)] = {static_cast<float>(dx), 0.f, static_cast<float>(dz)};
    }
  const Eigen::Matrix3d R = Eigen::AngleAxisd(0.1, Eigen::Vector3d(0.3, 1, 0.2).normalized()).toRotationMatrix();
  const Eigen::Vector3d t(0.004, -0.003, 0.002);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) s.truth.R[r * 3 + c] = R(r, c);
    s.truth.t[r] = t(r);
  }
  for (int k = 0; k < m; ++k) {
    const double fx = u(rng) * (nx - 1 - 1e-9), fy = u(rng) * (ny - 1 - 1e-9);
    const int i = static_cast<int>(fx), j = static_cast<int>(fy);
    const double ax = fx - i, ay = fy - j;
    slam::MatchEdge e;
    const int ids[4] = {node(i, j), node(i + 1, j), node(i, j + 1), node(i + 1, j + 1)};
    const double ws[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
    Eigen::Vector3d c = (pos(i, j) * ws[0] + pos(i + 1, j) * ws[1] + pos(i, j + 1) * ws[2] + pos(i + 1, j + 1) * ws[3]);
    Eigen::Vector3d disp = Eigen::Vector3d::Zero();
    for (int q = 0; q < 4; ++q) {
      e.node[q] = ids[q];
      e.w[q] = static_cast<float>(ws[q]);
      const Float3& d = s.truth.d[ids[q]];
      disp += ws[q] * Eigen::Vector3d(d.x, d.y, d.z);
    }
    Eigen::Vector3d obs = R * (c + disp) + t + noise * Eigen::Vector3d(g(rng), g(rng), g(rng));
    if (u(rng) < outliers) obs += 0.005 * Eigen::Vector3d(g(rng), g(rng), g(rng));
    for (int q = 0; q < 3; ++q) {
      e.p[q] = static_cast<float>(obs(q));
      e.c[q] = static_cast<float>(c(q));
    }
    e.weight = static_cast<float>(1.0 / (1.0 + 0.2 * u(rng)));
    p.matches.push_back(e);
  }
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i) {
      if (i + 1 < nx) p.arap.push_back({node(i, j), node(i + 1, j), static_cast<float>(std::exp(-0.5))});
      if (j + 1 < ny) p.arap.push_back({node(i, j), node(i, j + 1), static_cast<float>(std::exp(-0.5))});
      if (i + 1 < nx && j + 1 < ny) p.arap.push_back({node(i, j), node(i + 1, j + 1), static_cast<float>(std::exp(-1.0))});
    }
  p.lambda = 1.0;
  p.prior = 1e-3;
  p.huber_delta = 0.0015;
  // Initial state: perturbed pose, zero displacements (the prior's anchor too).
  const Eigen::Matrix3d R0 = Eigen::AngleAxisd(0.01, Eigen::Vector3d(1, 0, 0)).toRotationMatrix() * R;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) s.init.R[r * 3 + c] = R0(r, c);
    s.init.t[r] = t(r) + 0.001;
  }
  s.init.d.assign(p.num_nodes, Float3{});
  p.displacement_init = s.init.d;
  return s;
}

}  // namespace nrslam::test
