// Internal: the graph-refinement energy of pipeline 1 (PIPELINES.md step 6) as plain data, shared by
// the Ceres solver (CPU backend) and the Gauss-Newton / PCG solvers (CPU oracle and CUDA backend).
//
// State: the camera pose at t+1, world -> camera (x_c = R x_w + t), and node displacements d_i
// (canonical/world frame, metres). A template point with canonical position x_0 is seen at
// x_c = R (x_0 + sum_i w_i(x_0) d_i) + t.
//
// Energy (every term a sum of squares; the solvers minimise E):
//   match m:  rho_m( w_m |r_m|^2 ),  r_m = R^T (p_m - t) - sum_k w_mk d_{n_mk} - c_m
//             p_m = the match's observation at t+1 (camera frame), c_m = its canonical position
//             found from frame t (held fixed: the skinning weights w_mk are those of c_m),
//             w_m = 1 / (e_m + 1) with e_m the unit-free EMDQ error, rho = Huber with scale delta
//             on the weighted squared norm s = w_m |r_m|^2: rho(s) = s for s <= delta^2,
//             2 delta sqrt(s) - delta^2 otherwise (Ceres' HuberLoss(delta)).
//   ARAP e:   lambda * w_e |d_a - d_b|^2
//   prior i:  mu * |d_i - d_i^init|^2   (removes the translation gauge between pose and displacements;
//             mu small, e.g. 1e-3 of lambda)
// The total cost is E / 2 (Ceres' convention: cost = 1/2 sum rho(s)).
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

#include "nrslam/core/types.hpp"

namespace nrslam::slam {

inline constexpr int kMaxEdgeNodes = 8;  // skinning slots per match edge

struct MatchEdge {
  float p[3] = {0, 0, 0};        // observation at t+1, camera frame, metres
  float c[3] = {0, 0, 0};        // canonical position from frame t, metres
  std::int32_t node[kMaxEdgeNodes] = {-1, -1, -1, -1, -1, -1, -1, -1};  // -1 = unused slot
  float w[kMaxEdgeNodes] = {0, 0, 0, 0, 0, 0, 0, 0};                    // skinning weights of c
  float weight = 1;              // w_m = 1 / (e_m + 1), > 0
};

struct ArapEdge {
  std::int32_t a = 0, b = 0;
  float weight = 1;              // w_e
};

struct RefineProblem {
  std::vector<MatchEdge> matches;
  std::vector<ArapEdge> arap;
  int num_nodes = 0;
  double lambda = 1.0;           // global ARAP weight
  double prior = 1e-3;           // mu
  double huber_delta = 1e-3;     // metres (of sqrt(w_m) |r_m|); <= 0: no robust loss
  std::vector<Float3> displacement_init;  // num_nodes; the prior's anchor
};

// Pose as a rotation matrix (row-major) and translation, world -> camera.
struct RefineState {
  double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  double t[3] = {0, 0, 0};
  std::vector<Float3> d;         // num_nodes
};

// The match residual r_m for a state (host reference used by every solver's tests).
inline void MatchResidual(const MatchEdge& m, const RefineState& s, double r[3]) {
  const double q[3] = {m.p[0] - s.t[0], m.p[1] - s.t[1], m.p[2] - s.t[2]};
  for (int i = 0; i < 3; ++i) r[i] = s.R[0 * 3 + i] * q[0] + s.R[1 * 3 + i] * q[1] + s.R[2 * 3 + i] * q[2] - m.c[i];
  for (int k = 0; k < kMaxEdgeNodes; ++k) {
    if (m.node[k] < 0) continue;
    // In double, as the solvers do (a float product w * d rounded each term to ~6e-8 relative: on a
    // near-exact problem the cost differed from the solvers' by 2.5e-9 relative).
    const Float3& d = s.d[static_cast<std::size_t>(m.node[k])];
    const double w = m.w[k];
    r[0] -= w * d.x;
    r[1] -= w * d.y;
    r[2] -= w * d.z;
  }
}

inline double HuberRho(double s, double delta) {
  if (delta <= 0 || s <= delta * delta) return s;
  return 2.0 * delta * std::sqrt(s) - delta * delta;
}

// Cost = 1/2 E, the number every solver reports and the tests compare.
inline double EvaluateCost(const RefineProblem& p, const RefineState& s) {
  double e = 0;
  for (const MatchEdge& m : p.matches) {
    double r[3];
    MatchResidual(m, s, r);
    e += HuberRho(m.weight * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]), p.huber_delta);
  }
  for (const ArapEdge& a : p.arap) {
    const Float3& da = s.d[static_cast<std::size_t>(a.a)];
    const Float3& db = s.d[static_cast<std::size_t>(a.b)];
    const double x = da.x - db.x, y = da.y - db.y, z = da.z - db.z;
    e += p.lambda * a.weight * (x * x + y * y + z * z);
  }
  for (std::size_t i = 0; i < s.d.size() && i < p.displacement_init.size(); ++i) {
    const double x = s.d[i].x - p.displacement_init[i].x, y = s.d[i].y - p.displacement_init[i].y,
                 z = s.d[i].z - p.displacement_init[i].z;
    e += p.prior * (x * x + y * y + z * z);
  }
  return 0.5 * e;
}

}  // namespace nrslam::slam
