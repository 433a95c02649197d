// Internal: per-backend entry points of EMDQ. Pointers are HOST memory on both backends: the CUDA
// versions upload, run everything for the stage on the device in as few launches as possible (the
// whole EM loop is one persistent single-block kernel), and download the results.
#pragma once

#include <cstddef>
#include <cstdint>

#include "emdq/emdq_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::backends::emdq {

using kernels::emdq::Dq;
using kernels::emdq::V3;

// Stage C (the EM loop). In: x1, x2, neighbour lists (n * m2, -1 = unused), p (initial weights),
// dq/mu (R1P initialisation). Out: p, dq, mu (anchored), e2 of the last iteration, stats.
struct EmArgs {
  int n = 0;
  int m2 = 0;
  int dims = 2;
  const V3* x1 = nullptr;
  const V3* x2 = nullptr;
  // The neighbour graph (n * m2 slots, X1's m2 / 2 nearest then X2's): given here, or, with
  // nb_ids == nullptr (CUDA backend only), built on the device from the parameters below: the same
  // neighbour sets as the host grid kNN (keys float(d2) bits then id), slots in ascending id order,
  // w = exp(-beta d2) + 1e-8, 0 for the self slot with leave_one_out, times (mask_j + 0.1) with
  // weight_by_mask.
  const std::int32_t* nb_ids = nullptr;
  const double* nb_w = nullptr;
  int m_nb = 0;  // neighbours per space, self included (m2 = 2 m_nb)
  double beta = 1;
  bool leave_one_out = true;
  bool weight_by_mask = false;
  const std::uint8_t* r1p_mask = nullptr;  // n entries, with weight_by_mask
  double* p = nullptr;
  Dq* dq = nullptr;
  double* mu = nullptr;
  double* e2 = nullptr;
  double H2 = 1;
  double outlier_density = 1e-5;
  double sigma2 = 1;  // initial
  double gamma = 0.5; // initial (clamped)
  double gamma_min = 0.05, gamma_max = 0.95;
  double p_floor = 1e-5;
  double stop_tolerance = 0.005;
  int max_iterations = 15;
  bool authors_normaliser = false;
  bool align_signs = true;
};
struct EmStats {
  int iterations = 0;
  bool converged = false;
  double sigma2 = 0;
  double gamma = 0;
};

// The outlier term a * normaliser * (1 - gamma) / gamma of the posterior (inside the loop).
NRSLAM_HD double OutlierTerm(double a, double sigma2, double gamma, int dims, bool authors) {
  const double two_pi_s2 = 6.283185307179586 * sigma2;
  const double norm = authors ? two_pi_s2 : (dims == 3 ? two_pi_s2 * sqrt(two_pi_s2) : two_pi_s2);
  return a * norm * (1 - gamma) / gamma;
}

// Field queries. In: queries (host), inlier X2 positions (in inlier order), their match ids, per-match
// dq/mu, all X2 positions and e2. Out: mapped points, dq, mu, uncertainty per query.
struct FieldArgs {
  std::size_t num_queries = 0;
  const V3* queries = nullptr;
  int num_inliers = 0;
  const V3* x2_inliers = nullptr;
  const std::int32_t* inlier_ids = nullptr;
  int n = 0;
  const V3* x2 = nullptr;
  const Dq* dq = nullptr;
  const double* mu = nullptr;
  const double* e2 = nullptr;
  int dims = 2;
  int k_field = 32;
  int k_unc = 16;
  double beta2 = 0;
  double unc_mult = 1, unc_len2 = 1;
  bool align_signs = true;
  V3* out_x = nullptr;
  Dq* out_dq = nullptr;
  double* out_mu = nullptr;
  double* out_unc = nullptr;
  bool profile = false;  // CUDA: print the phases of the call (host clock and kernel events) to stderr
};

// R1P-RANSAC trial scoring: for each anchor b = anchors[k], the re-weighted fit of a similarity
// (irls passes) and the distances d_j kept from the start of the last pass (as the spec). Out per
// trial: R (9, row-major), mu, count(d < H), score = sum exp(-d^2 / 2H^2), and d (num_trials * n);
// d is the (kappa-scaled) residual, 1e8 outside the support window.
struct R1pArgs {
  int n = 0;
  int dims = 2;
  int num_trials = 0;
  int irls_iterations = 3;
  const V3* x1 = nullptr;
  const V3* x2 = nullptr;
  const std::int32_t* anchors = nullptr;
  double H = 1;
  // Local support window: only matches with |x2_j - x2_b|^2 < support_radius2 are fitted and
  // counted (the others get d = 1e8); 0 = all. out_local: matches in the window, anchor included.
  double support_radius2 = 0;
  int* out_local = nullptr;
  // Distance-relative tolerance: d_j is scaled by H / (H + kappa |x2_j - x2_b|) (0 = off).
  double kappa = 0;
  double* out_R = nullptr;
  double* out_mu = nullptr;
  int* out_count = nullptr;
  double* out_score = nullptr;
  double* out_dist = nullptr;
};

// Largest k of field queries on the CUDA backend (per-thread selection lists).
inline constexpr int kMaxFieldK = 64;

// Stages A-C in one device sequence (CUDA, device neighbour graph): the R1P trials scored at once,
// the sequential accept / stop rule replayed on the device (the host loop's logic and arithmetic),
// the initial posteriors, the neighbour graph and the EM loop; one upload, one download, no host
// round trip in between. The EM stage is skipped when the replay fails the ratio check (`failed`).
struct R1pEmArgs {
  // R1P (see R1pArgs and the host loop in emdq.cpp).
  int num_trials = 0;                       // T = min(max_r1p_trials, n)
  const std::int32_t* anchors = nullptr;    // the first T of the shuffled order
  int irls_iterations = 3;
  double H = 1, kappa = 0, support_radius2 = 0;
  int min_inliers = 10, min_local_inliers = 2;
  bool check_scale = false;
  double min_scale = 0, max_scale = 0;
  double log_fail = -1;                     // log(1 - confidence), computed on the host
  double min_r1p_ratio = 0;
  std::uint8_t* mask = nullptr;             // out: the R1P inlier mask (n entries, host)
  // The EM stage as for RunEm with the graph built on the device (em.nb_ids == nullptr; em.r1p_mask
  // is not read: the mask comes from the replay). em.p / em.dq / em.mu are outputs only: their
  // initial values (and em.gamma) come from the replay; em.sigma2 is the initial H^2.
  EmArgs em;
  bool profile = false;  // print the device time of each kernel to stderr
};
struct R1pSummary {
  int scored = 0, rejected_scale = 0, rejected_count = 0, num_inliers = 0;
  int failed = 0;  // ratio < min_r1p_ratio or no R1P inlier: the EM did not run
  double ratio = 0;
};

namespace cpu {
Status RunEm(const Context& ctx, const EmArgs& a, EmStats* stats);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
Status RunEm(const Context& ctx, const EmArgs& a, EmStats* stats);
// All trials at once (one block per trial, one launch); the host replays the accept/stop logic.
Status ScoreR1pTrials(const Context& ctx, const R1pArgs& a);
// Brute-force k-nearest selection per query (ties by index, as the CPU kd-tree), then the same blend.
Status EvaluateField(const Context& ctx, const FieldArgs& a);
Status RunR1pEm(const Context& ctx, const R1pEmArgs& a, R1pSummary* r1p, EmStats* stats);
// NRSLAM_EMDQ_CUDA_FUSED=0 turns RunR1pEm off (the host-replay path runs instead).
bool R1pEmFusedWanted();
}  // namespace cuda
#endif

}  // namespace nrslam::backends::emdq
