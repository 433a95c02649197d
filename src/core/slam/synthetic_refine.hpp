// Internal, header-only: synthetic refinement problems with known ground truth, shared by the tests
// (tests/slam, tests/cuda) and the benchmark (benchmarks/suite_refine.cpp).
//
// A nodes_x x nodes_y node grid (spacing h) on a gently curved sheet z = 0.003 sin(x/0.02) cos(y/0.02)
// in the canonical (world) frame; ARAP edges between 8-neighbours with w_e = exp(-|x_a - x_b|^2 /
// (2 h^2)) (a 20 x 15 grid gives 1097 edges); matches at uniform random canonical positions c_m on
// the sheet, each bound to its k nearest nodes (k uniform in [min_k, max_k]) with Gaussian weights
// (sigma = h) normalised to sum 1. Ground truth: a smooth displacement field
//   d(x) = A (sin(pi u) sin(pi v), 0.5 sin(2 pi u) cos(pi v), 0.7 cos(pi u) sin(pi v)) - mean,
// u, v in [0, 1] across the grid (zero mean, so the prior's translation gauge matches the pose),
// and a camera pose looking at the sheet from ~80 mm. Observations p_m = R (c_m + sum w d) + t +
// N(0, noise^2) per axis; outlier_fraction of them moved by a random offset of outlier_min..max
// metres. EMDQ-like errors e_m ~ U(0, 0.5) (weights 1 / (e + 1)). The initial state is the ground
// truth pose rotated by init_rotation_deg about a random axis and shifted by init_translation, and
// displacements with N(0, init_displacement_noise^2) added per node; the prior anchors to them.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <utility>
#include <vector>

#include "refine_problem.hpp"

namespace nrslam::slam {

struct SyntheticRefineOptions {
  int nodes_x = 20, nodes_y = 15;
  double spacing = 0.005;  // metres
  int num_matches = 500;
  int min_nodes_per_match = 4, max_nodes_per_match = 8;
  double displacement_amplitude = 0.002;  // metres
  double noise = 0.0002;                  // metres, per axis
  double outlier_fraction = 0.1;
  double outlier_min = 0.005, outlier_max = 0.02;  // metres
  double init_rotation_deg = 2.0;
  double init_translation = 0.003;         // metres
  double init_displacement_noise = 0.0005;  // metres, per axis
  double lambda = 0.2;                     // RefineProblem::lambda
  double prior_ratio = 1e-3;               // prior = prior_ratio * lambda
  double huber_delta = 1e-3;               // metres
  std::uint64_t seed = 1;
};

struct SyntheticRefine {
  RefineProblem problem;
  RefineState truth;    // ground-truth pose and displacements
  RefineState initial;  // the solver's starting point
  std::vector<Float3> node_positions;  // canonical
  std::vector<char> outlier;           // per match
};

namespace synthetic_detail {
inline void AxisAngle(const double axis[3], double angle, double R[9]) {
  const double n = std::sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
  const double x = axis[0] / n, y = axis[1] / n, z = axis[2] / n, c = std::cos(angle), s = std::sin(angle),
               C = 1 - c;
  const double r[9] = {c + x * x * C,     x * y * C - z * s, x * z * C + y * s, y * x * C + z * s, c + y * y * C,
                       y * z * C - x * s, z * x * C - y * s, z * y * C + x * s, c + z * z * C};
  std::copy(r, r + 9, R);
}
inline void Mul3(const double A[9], const double B[9], double C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) C[i * 3 + j] = A[i * 3] * B[j] + A[i * 3 + 1] * B[3 + j] + A[i * 3 + 2] * B[6 + j];
}
inline double Sheet(double x, double y) { return 0.003 * std::sin(x / 0.02) * std::cos(y / 0.02); }
}  // namespace synthetic_detail

inline SyntheticRefine MakeSyntheticRefine(const SyntheticRefineOptions& o = {}) {
  namespace sd = synthetic_detail;
  constexpr double kPi = 3.14159265358979323846;
  SyntheticRefine s;
  std::mt19937_64 rng(o.seed);
  std::normal_distribution<double> normal(0.0, 1.0);
  std::uniform_real_distribution<double> uni(0.0, 1.0);
  const int nx = o.nodes_x, ny = o.nodes_y, n = nx * ny;
  const double h = o.spacing, wx = (nx - 1) * h, wy = (ny - 1) * h;
  RefineProblem& p = s.problem;
  p.num_nodes = n;
  p.lambda = o.lambda;
  p.prior = o.prior_ratio * o.lambda;
  p.huber_delta = o.huber_delta;
  s.node_positions.resize(n);
  for (int iy = 0; iy < ny; ++iy)
    for (int ix = 0; ix < nx; ++ix) {
      const double x = ix * h, y = iy * h;
      s.node_positions[iy * nx + ix] = {static_cast<float>(x), static_cast<float>(y), static_cast<float>(sd::Sheet(x, y))};
    }
  // ARAP: 8-neighbourhood, each pair once.
  for (int iy = 0; iy < ny; ++iy)
    for (int ix = 0; ix < nx; ++ix) {
      const int a = iy * nx + ix;
      const int off[4][2] = {{1, 0}, {0, 1}, {1, 1}, {-1, 1}};
      for (const auto& d : off) {
        const int jx = ix + d[0], jy = iy + d[1];
        if (jx < 0 || jx >= nx || jy >= ny) continue;
        const int b = jy * nx + jx;
        const Float3 pa = s.node_positions[a], pb = s.node_positions[b];
        const double dx = pa.x - pb.x, dy = pa.y - pb.y, dz = pa.z - pb.z;
        p.arap.push_back({a, b, static_cast<float>(std::exp(-(dx * dx + dy * dy + dz * dz) / (2 * h * h)))});
      }
    }
  // Ground-truth displacements (zero mean).
  std::vector<Float3> dgt(n);
  double mean[3] = {0, 0, 0};
  std::vector<double> raw(3 * static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) {
    const double u = s.node_positions[i].x / wx, v = s.node_positions[i].y / wy, A = o.displacement_amplitude;
    raw[3 * i + 0] = A * std::sin(kPi * u) * std::sin(kPi * v);
    raw[3 * i + 1] = A * 0.5 * std::sin(2 * kPi * u) * std::cos(kPi * v);
    raw[3 * i + 2] = A * 0.7 * std::cos(kPi * u) * std::sin(kPi * v);
    for (int k = 0; k < 3; ++k) mean[k] += raw[3 * i + k] / n;
  }
  // Remove the field's rotation-like part in the ARAP metric: omega minimising
  // sum_e w_e |(d_a - d_b) - omega x (x_a - x_b)|^2, then d -= omega x (x - centroid). Without this
  // the energy would rather explain that part by the camera rotation (ARAP alone pins rotation vs a
  // rotation-shaped displacement field), and its minimum would sit away from the ground truth.
  {
    double K[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, b[3] = {0, 0, 0};
    for (const ArapEdge& e : p.arap) {
      const Float3 xa = s.node_positions[e.a], xb = s.node_positions[e.b];
      const double dx[3] = {xa.x - xb.x, xa.y - xb.y, static_cast<double>(xa.z) - xb.z};
      const double dd[3] = {raw[3 * e.a] - raw[3 * e.b], raw[3 * e.a + 1] - raw[3 * e.b + 1],
                            raw[3 * e.a + 2] - raw[3 * e.b + 2]};
      const double xx = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) K[i * 3 + j] += e.weight * ((i == j ? xx : 0.0) - dx[i] * dx[j]);
      b[0] += e.weight * (dx[1] * dd[2] - dx[2] * dd[1]);
      b[1] += e.weight * (dx[2] * dd[0] - dx[0] * dd[2]);
      b[2] += e.weight * (dx[0] * dd[1] - dx[1] * dd[0]);
    }
    // 3 x 3 solve by Cramer's rule.
    auto det3 = [](const double* m) {
      return m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6]);
    };
    const double D = det3(K);
    double om[3] = {0, 0, 0};
    if (std::abs(D) > 0)
      for (int c = 0; c < 3; ++c) {
        double Kc[9];
        std::copy(K, K + 9, Kc);
        for (int r = 0; r < 3; ++r) Kc[r * 3 + c] = b[r];
        om[c] = det3(Kc) / D;
      }
    double cen[3] = {0, 0, 0};
    for (int i = 0; i < n; ++i) {
      cen[0] += s.node_positions[i].x / n;
      cen[1] += s.node_positions[i].y / n;
      cen[2] += s.node_positions[i].z / n;
    }
    for (int k = 0; k < 3; ++k) mean[k] = 0;
    for (int i = 0; i < n; ++i) {
      const double x[3] = {s.node_positions[i].x - cen[0], s.node_positions[i].y - cen[1], s.node_positions[i].z - cen[2]};
      raw[3 * i + 0] -= om[1] * x[2] - om[2] * x[1];
      raw[3 * i + 1] -= om[2] * x[0] - om[0] * x[2];
      raw[3 * i + 2] -= om[0] * x[1] - om[1] * x[0];
      for (int k = 0; k < 3; ++k) mean[k] += raw[3 * i + k] / n;
    }
  }
  for (int i = 0; i < n; ++i)
    dgt[i] = {static_cast<float>(raw[3 * i] - mean[0]), static_cast<float>(raw[3 * i + 1] - mean[1]),
              static_cast<float>(raw[3 * i + 2] - mean[2])};
  // Ground-truth pose: the camera ~80 mm above the sheet centre, tilted.
  {
    const double axis[3] = {1.0, 0.3, 0.0};
    double Rx[9], Rz[9];
    sd::AxisAngle(axis, 0.25, Rx);
    const double zaxis[3] = {0, 0, 1};
    sd::AxisAngle(zaxis, 0.4, Rz);
    sd::Mul3(Rx, Rz, s.truth.R);
    const double centre[3] = {wx / 2, wy / 2, 0.0};
    for (int i = 0; i < 3; ++i)
      s.truth.t[i] = -(s.truth.R[i * 3] * centre[0] + s.truth.R[i * 3 + 1] * centre[1] + s.truth.R[i * 3 + 2] * centre[2]) +
                     (i == 2 ? 0.08 : 0.0);
  }
  s.truth.d = dgt;
  // Matches.
  p.matches.resize(o.num_matches);
  s.outlier.assign(o.num_matches, 0);
  std::vector<std::pair<double, int>> dist(n);
  for (int m = 0; m < o.num_matches; ++m) {
    MatchEdge& e = p.matches[m];
    const double cx = uni(rng) * wx, cy = uni(rng) * wy, cz = sd::Sheet(cx, cy);
    e.c[0] = static_cast<float>(cx);
    e.c[1] = static_cast<float>(cy);
    e.c[2] = static_cast<float>(cz);
    const int k = o.min_nodes_per_match +
                  static_cast<int>(uni(rng) * (o.max_nodes_per_match - o.min_nodes_per_match + 1) * 0.999999);
    for (int i = 0; i < n; ++i) {
      const Float3 q = s.node_positions[i];
      const double dx = q.x - e.c[0], dy = q.y - e.c[1], dz = q.z - e.c[2];
      dist[i] = {dx * dx + dy * dy + dz * dz, i};
    }
    std::partial_sort(dist.begin(), dist.begin() + k, dist.end());
    double wsum = 0, w[kMaxEdgeNodes];
    for (int j = 0; j < k; ++j) {
      w[j] = std::exp(-dist[j].first / (2 * h * h));
      wsum += w[j];
    }
    double warped[3] = {e.c[0], e.c[1], e.c[2]};
    for (int j = 0; j < k; ++j) {
      e.node[j] = dist[j].second;
      e.w[j] = static_cast<float>(w[j] / wsum);
      const Float3 d = dgt[dist[j].second];
      warped[0] += e.w[j] * d.x;
      warped[1] += e.w[j] * d.y;
      warped[2] += e.w[j] * d.z;
    }
    double pc[3];
    for (int i = 0; i < 3; ++i)
      pc[i] = s.truth.R[i * 3] * warped[0] + s.truth.R[i * 3 + 1] * warped[1] + s.truth.R[i * 3 + 2] * warped[2] +
              s.truth.t[i] + o.noise * normal(rng);
    if (uni(rng) < o.outlier_fraction) {
      s.outlier[m] = 1;
      double dir[3] = {normal(rng), normal(rng), normal(rng)};
      const double len = std::sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
      const double mag = o.outlier_min + uni(rng) * (o.outlier_max - o.outlier_min);
      for (int i = 0; i < 3; ++i) pc[i] += mag * dir[i] / len;
    }
    for (int i = 0; i < 3; ++i) e.p[i] = static_cast<float>(pc[i]);
    e.weight = static_cast<float>(1.0 / (1.0 + 0.5 * uni(rng)));
  }
  // Initial state.
  {
    double axis[3] = {normal(rng), normal(rng), normal(rng)};
    double dR[9];
    sd::AxisAngle(axis, o.init_rotation_deg * kPi / 180.0, dR);
    sd::Mul3(dR, s.truth.R, s.initial.R);
    double dir[3] = {normal(rng), normal(rng), normal(rng)};
    const double len = std::sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
    for (int i = 0; i < 3; ++i) s.initial.t[i] = s.truth.t[i] + o.init_translation * dir[i] / len;
    s.initial.d.resize(n);
    for (int i = 0; i < n; ++i)
      s.initial.d[i] = {static_cast<float>(dgt[i].x + o.init_displacement_noise * normal(rng)),
                        static_cast<float>(dgt[i].y + o.init_displacement_noise * normal(rng)),
                        static_cast<float>(dgt[i].z + o.init_displacement_noise * normal(rng))};
    p.displacement_init = s.initial.d;
  }
  return s;
}

// Errors of a state against the ground truth: rotation (degrees), camera translation (metres, of
// the camera -> world translation, i.e. the camera centre), and the RMS displacement error.
struct RefineErrors {
  double rotation_deg = 0, translation = 0, displacement_rms = 0;
};
inline RefineErrors CompareRefine(const RefineState& a, const RefineState& b) {
  RefineErrors e;
  double tr = 0;  // trace(Ra^T Rb)
  for (int i = 0; i < 9; ++i) tr += a.R[i] * b.R[i];
  e.rotation_deg = std::acos(std::clamp((tr - 1) / 2, -1.0, 1.0)) * 180.0 / 3.14159265358979323846;
  double ca[3], cb[3];
  for (int i = 0; i < 3; ++i) {
    ca[i] = -(a.R[i] * a.t[0] + a.R[3 + i] * a.t[1] + a.R[6 + i] * a.t[2]);
    cb[i] = -(b.R[i] * b.t[0] + b.R[3 + i] * b.t[1] + b.R[6 + i] * b.t[2]);
  }
  e.translation = std::sqrt((ca[0] - cb[0]) * (ca[0] - cb[0]) + (ca[1] - cb[1]) * (ca[1] - cb[1]) +
                            (ca[2] - cb[2]) * (ca[2] - cb[2]));
  double ss = 0;
  const std::size_t n = std::min(a.d.size(), b.d.size());
  for (std::size_t i = 0; i < n; ++i) {
    const double x = a.d[i].x - b.d[i].x, y = a.d[i].y - b.d[i].y, z = a.d[i].z - b.d[i].z;
    ss += x * x + y * y + z * z;
  }
  e.displacement_rms = n ? std::sqrt(ss / n) : 0.0;
  return e;
}

}  // namespace nrslam::slam
