// nrslam: EMDQ mismatch removal and smooth deformation field (expectation maximisation over dual
// quaternions), in 2D (pixels) and 3D (metres). Specification: design/EMDQ.md.
//
// Input: N putative matches (x1_i, x2_i). Every match carries a similarity (sigma_i, mu_i), a dual
// quaternion plus a scale, with x1 ~= mu_i * (R_i x2 + t_i): the field maps X2 coordinates into X1
// coordinates. Stages:
//   A. R1P-RANSAC: re-weighted one-point RANSAC trials give a piecewise-rigid initialisation.
//   B. Neighbour graph (once): the M nearest matches of each match in X1 and, separately, in X2
//      (kd-tree, O(N log N)), raw weight exp(-d^2 / r^2) + 1e-8, self weight 0 (leave-one-out).
//   C. EM: blend neighbours' (sigma, mu) with weights p_j K_ij, leave-one-out residual e_i, posterior
//      p_i under a Gaussian inlier / uniform outlier mixture, update sigma^2 and gamma, re-anchor each
//      sigma_i so that it reproduces its own match exactly; stop when mean |p - p_prev| < tolerance.
//   Inliers: p_i > 0.5 and e_i^2 < H^2 (Hd^2 with EmdqOptions::decision_threshold_px).
//   Optional D. Local affine refinement of the decision (EmdqOptions::refine_*, host side on both
//      backends): a second EM on leave-one-out local affine residuals, with a noise-level test.
// The dense field is evaluated at arbitrary X2 points from the nearest EMDQ inliers (kd-tree), with
// the uncertainty estimate of the authors' C++ code.
//
// Dual quaternions are stored as 8 doubles [r_w r_x r_y r_z | d_w d_x d_y d_z] (Hamilton
// convention, sigma = r + eps * 1/2 (0,t) r). In 2D the motion is a rotation about z plus an in-plane
// translation: only [r_w, r_z | d_x, d_y] are non-zero (the 4-number 2D layout of the spec).
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

// [r_w r_x r_y r_z | d_w d_x d_y d_z]; not necessarily unit (warps divide by |r|^2).
using EmdqDualQuaternion = std::array<double, 8>;

// Which Gaussian normaliser the posterior uses.
enum class EmdqNormaliser {
  kGaussianDOver2,  // a * (2 pi sigma^2)^(D/2) in the initialisation and the loop (correct density)
  kAuthorsCpp,      // a * sigma^2 at the initialisation and a * (2 pi sigma^2) in the loop, any D
};
NRSLAM_EXPORT std::string_view ToString(EmdqNormaliser n);

// Field model of the leave-one-out refinement of the decision (EmdqOptions::refine_model).
enum class EmdqRefineModel {
  kAffine,      // x1 ~ A x2 + b (2D and 3D)
  kProjective,  // 2D: x1 ~ (A x2 + b) / (1 + c^T x2), a local homography (8 dof); 3D uses the affine
};
NRSLAM_EXPORT std::string_view ToString(EmdqRefineModel m);

struct NRSLAM_EXPORT EmdqOptions {
  // ---- 2D scale (pixels) --------------------------------------------------------------------------
  // Image scale factor of the pixel thresholds. > 0: used as is. 0: from image_width/height when both
  // are set, 1/2 (W / scale_ref_width + H / scale_ref_height), else the same formula on the bounding
  // box of all points (X1 and X2 together). Ignored in 3D.
  double scale = 0.0;
  int image_width = 0;   // pixels; 0 = unknown. >= 0
  int image_height = 0;  // pixels; 0 = unknown. >= 0
  // Reference frame size of scale = 1, pixels. Authors' C++ demo 480 x 270 (default), MATLAB 800 x 600.
  double scale_ref_width = 480.0;
  double scale_ref_height = 270.0;
  // Inlier threshold H at scale 1, pixels (H = 20 px * scale). > 0
  double threshold_px = 20.0;
  // Final inlier decision p > 0.5 and e^2 < Hd^2 with Hd = decision_threshold_px * scale, pixels at
  // scale 1; 0 = H (the EM threshold, the authors' rule). A tighter Hd keeps R1P and the EM loop at H
  // but rejects matches the smooth field misses by more than Hd (e.g. rigid scenes scored at 3 px).
  // >= 0
  double decision_threshold_px = 0.0;
  // EM neighbour kernel radius r at scale 1, pixels (K = exp(-d^2 / r^2)). > 0
  double kernel_radius_px = 80.0;
  // Outlier density a at scale 1, per px^2 (a = 1e-5 / scale^2). > 0
  double outlier_density_px = 1e-5;
  // Dense-field kernel exp(-beta2 d^2), beta2 at scale 1, per px^2 (beta2 = 0.001 / scale^2). > 0
  double field_beta_px = 0.001;

  // ---- 3D scale (metres) --------------------------------------------------------------------------
  // Scene size s, metres. > 0: used as is; 0: mean RMS radius of X1 and X2 about their centroids.
  double scale_3d = 0.0;
  double threshold_rel_3d = 0.1;       // H = threshold_rel_3d * s. > 0
  double kernel_radius_rel_3d = 0.3;   // r = kernel_radius_rel_3d * s. > 0
  double decision_threshold_rel_3d = 0.0;  // final decision Hd = this * s; 0 = H. >= 0
  // a = outlier_density_rel_3d / s^3 (per m^3). > 0. The authors use 20; with the (2 pi sigma^2)^(3/2)
  // normaliser and the count-based gamma that value makes every posterior < 0.5 at 85 % outliers
  // (gamma collapses to its floor), so nrslam defaults to 1 (docs/emdq.md). The presets keep 20.
  double outlier_density_rel_3d = 1.0;
  // Dense-field kernel in 3D: beta2 = field_beta_rel_3d / r^2 (6.4 keeps the 2D ratio beta2 r^2). > 0
  double field_beta_rel_3d = 6.4;

  // ---- R1P-RANSAC ---------------------------------------------------------------------------------
  int max_r1p_trials = 100;        // T = min(max_r1p_trials, N). >= 1
  double r1p_confidence = 0.95;    // adaptive stop. In (0, 1)
  int irls_iterations = 3;         // re-weighting passes per trial. >= 1
  int min_inliers = 15;            // n_min per trial (authors' C++ 15, MATLAB 5). >= 2; also the minimum N
  bool check_scale = true;         // reject trials with mu outside [min_scale, max_scale]
  double min_scale = 0.2;          // > 0
  double max_scale = 5.0;          // > min_scale
  double min_r1p_ratio = 0.05;     // abort (kNotConverged) when the R1P inlier ratio is below. In [0, 1)
  // Distance-relative R1P tolerance kappa (unit-free; 0 = the authors' rule). A trial's similarity,
  // fitted at anchor b, is off by about kappa * |x2_j - x2_b| at match j when the true local map is
  // not a similarity (perspective, anisotropic stretch): with kappa > 0 the trial's residuals are
  // measured against H + kappa * |x2_j - x2_b| instead of H (IRLS weights, support count, consensus
  // and the best-fit assignment all use d_j * H / (H + kappa |x2_j - x2_b|)). >= 0
  double r1p_distance_tolerance = 0.0;
  // Local R1P support window: a trial's similarity is fitted to, and its support counted over, only
  // the matches whose X2 point lies within rho of the anchor's (a local similarity judged locally).
  // rho = r1p_support_radius_px * scale in 2D (pixels at scale 1), r1p_support_radius_rel_3d * s in
  // 3D; 0 = all matches (authors). A window holding n_b of the N matches needs
  // max(r1p_min_local_inliers, ceil(min_inliers * n_b / N)) supporters (at most min_inliers; exactly
  // min_inliers when the window holds every match). >= 0
  double r1p_support_radius_px = 0.0;
  double r1p_support_radius_rel_3d = 0.0;
  int r1p_min_local_inliers = 5;   // >= 2 (MATLAB n_min)

  // ---- Neighbour graph and EM ---------------------------------------------------------------------
  int neighbours = 50;             // M per space (X1 and X2): 2M candidates. >= 1 (capped at N)
  bool leave_one_out = true;       // self weight 0 (authors' C++ too); false: self keeps its raw weight
  bool weight_by_r1p_mask = false; // MATLAB: raw weight * (mask_r1p + 0.1)
  int max_iterations = 15;         // >= 1
  double stop_tolerance = 0.005;   // mean |p - p_prev|, checked from the 2nd iteration on. >= 0
  double p_floor = 1e-5;           // posterior floor. In [0, 0.5)
  double gamma_min = 0.05, gamma_max = 0.95;  // inlier-ratio clamp. 0 < min <= max < 1
  EmdqNormaliser normaliser = EmdqNormaliser::kGaussianDOver2;
  // Align each neighbour's quaternion to the hemisphere of the largest-weight neighbour before
  // blending (authors: no alignment) and divide the blend by |r| (does not change the transform).
  bool align_signs = true;

  // ---- Final decision: local affine refinement ---------------------------------------------------
  // refine_iterations > 0 runs, after the EM loop, a second EM on the host (both backends) whose
  // field model is a leave-one-out local affine fit instead of the blend of similarities: match i is
  // predicted by the weighted least-squares affine map x1 ~ A x2 + b of its graph neighbours j != i,
  // weights p_j exp(-d_ij^2 / h_i^2), A shrunk toward the EM similarity mu_i R_i by a ridge
  // refine_ridge * h_i^2; residual e_i, then sigma^2, gamma and the posterior p_i of the same
  // Gaussian / uniform mixture (initialised from the EM's p). The affine model is exact to first
  // order, so on rigid scenes with perspective the residual of a true match is close to its
  // localisation noise (the similarity blend is off by several px there). Decision: p_i > 0.5,
  // e_i^2 < Hd^2 and, with refine_confidence > 0, the noise test
  // e_i^2 < chi2_D(refine_confidence) * s_n^2 * (1 + lev_i), where lev_i = sum_j l_j^2 is the
  // variance factor of the leave-one-out prediction (l: the local linear smoother's equivalent
  // kernel; an isolated match, predicted from few or far neighbours, is allowed a larger residual)
  // and s_n^2 the per-axis noise variance: with refine_robust_noise the median of e^2 / (1 + lev)
  // over the refined inliers / the chi2_D median (robust to mislocalised matches a few px off,
  // which the uniform outlier term keeps at p > 0.5), else the mixture's sigma^2 / D.
  // 0 = off (the EM decision, the authors' rule).
  int refine_iterations = 0;       // at most; stops like the EM (mean |p - p_prev| < stop_tolerance). >= 0
  // Adaptive bandwidth: h_i = distance (in X2) to the refine_neighbours-th nearest current inlier
  // among i's graph neighbours, at most refine_bandwidth_cap * r (r: the EM kernel radius; the cap is
  // 1 by default); 0 = h_i = that cap. >= 0
  int refine_neighbours = 10;
  double refine_ridge = 1e-3;      // >= 0
  // true: an inlier must also have the EM's p > 0.5; false: the refined posterior alone decides
  // (it may re-admit a match the similarity blend missed).
  bool refine_require_em = false;
  double refine_confidence = 0.999;  // In [0, 1); 0 = no noise test (chi2_2(0.999) = 13.8)
  bool refine_robust_noise = true;
  // Local model of the refinement. kProjective (2D only; 3D keeps the affine): a weighted
  // leave-one-out homography x1 ~ (A u + b) / (1 + c^T u), u = x2 - x2_i, fitted linearly
  // (inhomogeneous DLT in coordinates centred at match i and divided by h_i, then one pass re-weighted
  // by 1 / (1 + c^T u)^2 toward the geometric error), A shrunk toward mu_i R_i and the normalised
  // perspective term c h_i toward 0 by refine_projective_ridge (refine_ridge is the affine's; A and
  // c are nearly collinear, so the projective ridge must be small). Exact for a planar scene at
  // any bandwidth, so refine_bandwidth_cap can exceed 1. Falls back to the affine fit of the same
  // match when its neighbourhood holds fewer than 8 effective neighbours (W^2 / sum w^2), the solve
  // is not finite, or 1 + c^T u <= 0.25 at a weighted neighbour (the fit's horizon crosses it).
  EmdqRefineModel refine_model = EmdqRefineModel::kAffine;
  // Bandwidth cap: h_i <= refine_bandwidth_cap * r (also h_i when fewer than refine_neighbours
  // inliers are in the graph lists). 1 = the EM kernel radius. > 0, finite
  double refine_bandwidth_cap = 1.0;
  double refine_projective_ridge = 1e-6;  // >= 0, finite
  // true: the refinement's M-step takes sigma^2 = D * (median of e^2 / (1 + lev) over the current
  // inliers) / chi2_D median instead of the posterior-weighted mean, so matches far off the local
  // fit (mismatch clusters, a contaminated first fit) lose their weight in the next fit. false: the
  // mixture's mean (LocalAffine).
  bool refine_robust_sigma = false;
  // The refinement's posterior uses the outlier density a * refine_outlier_density_scale (a: the
  // EM's). > 1 sharpens the posterior: with a = 1e-5 / scale^2 (about 1 / image area) a match up to
  // ~3.7 sigma off keeps p > 0.5 and full weight in the next fit. > 0, finite
  double refine_outlier_density_scale = 1.0;
  // Epipolar re-admission (2D, with the refinement; 0 = off): a fundamental matrix is fitted to the
  // refined inliers (normalised 8-point + Cauchy IRLS on the Sampson distance) and a rejected match
  // with refined e^2 < Hd^2 is re-admitted when its squared Sampson distance is below
  // chi2_1(refine_epipolar_confidence) * s_F^2 (s_F^2: robust Sampson variance of the inliers), so
  // that true matches with depth parallax in rigid non-planar scenes are kept. Skipped when a
  // single homography explains the inliers (planar scene: F undetermined), i.e. when the median
  // squared transfer error of a robust (Cauchy-reweighted DLT) global homography fitted to the
  // inliers is <= refine_planar_factor * chi2_2 median * s_n^2 (s_n^2: the refinement's noise
  // variance). In [0, 1)
  double refine_epipolar_confidence = 0.0;
  double refine_planar_factor = 1.5;  // >= 0, finite (docs/emdq.md: chosen on the evaluation pairs)
  // Local consensus inside the refinement (0 = off: least-squares fits over all weighted
  // neighbours; off in every preset). In every refinement iteration, before match i's leave-one-out
  // fit, this many minimal samples (4 matches for the local homography, D + 1 for the affine) are
  // drawn uniformly from i's graph neighbours that are current inliers (refined p > 0.5; never i)
  // by a generator seeded from `seed`, i and the iteration (deterministic, independent of the
  // thread count). Each sample's exact model is scored by the refine_consensus_quantile order
  // statistic of its squared residuals over those neighbours (least quantile of squares: no
  // threshold; robust while that fraction of them is consistent). The best model's order statistic
  // gives the local noise scale s^2 (per axis, / chi2_D(quantile), times Rousseeuw's small-sample
  // factor (1 + 5 / (n - sample))^2) and tau^2 = chi2_D(refine_consensus_confidence) s^2; then up
  // to three times: a least-squares refit on the consensus set {e^2 < tau^2}, s^2 re-estimated from
  // the median of the refit's residuals over its set, and the set taken again. Neighbours outside
  // the final set get weight 0 in the weighted fit (refine_model) that predicts match i, so a
  // cluster of mutually consistent mismatches beside true matches no longer pulls the true matches'
  // fits. No effect where the pool has fewer than sample + 2 members. Measured with Rigid() (128
  // samples, quantile 1/3, docs/emdq.md "Local consensus"): graf 1->4 F1 0.791 -> 0.923, but recall
  // lost on the other rigid and tissue pairs and 6-30x the cost. >= 0
  int refine_consensus_samples = 0;
  double refine_consensus_confidence = 0.99;  // In (0, 1) (chi2_2(0.99) = 9.21: tau = 3.03 s in 2D)
  double refine_consensus_quantile = 0.5;     // In (0, 1); 1/3 in the measured setting
  // ---- Dense field --------------------------------------------------------------------------------
  // Field queries blend the k nearest EMDQ inliers (authors: all N). >= 1
  int field_neighbours = 32;
  // The uncertainty min_i [e_i^2 + exp(0.003 d_i^2 / scale^2)] is taken over the k nearest matches. >= 1
  int uncertainty_neighbours = 16;

  // Seed of the R1P trial order; results are deterministic for a seed.
  std::uint64_t seed = 0;

  // The authors' C++ behaviour (EMDQ_C): (2 pi sigma^2) normaliser, no sign alignment.
  static EmdqOptions AuthorsCpp();
  // The authors' MATLAB parameters: 800 x 600 scale reference, n_min 5, no mu check, R1P mask in the kernel.
  static EmdqOptions AuthorsMatlab();
  // For rigid or near-rigid scenes scored against a tight (few px) ground truth: the defaults plus
  // the distance-relative R1P tolerance (kappa = 0.05) and the local affine refinement of the
  // decision (10 iterations, refine_neighbours 10, confidence 0.999, robust noise). Measured in
  // docs/emdq.md: better F1 than the defaults on the graf / MAGSAC pairs and the deformable tissue
  // pairs, lower recall than the defaults on sparse non-rigid synthetic sets (>= 85 % outliers,
  // N = 500).
  static EmdqOptions LocalAffine();
  // For rigid planar or near-planar scenes scored against a tight (few px) ground truth:
  // LocalAffine with the local projective model of the refinement (refine_model = kProjective,
  // refine_projective_ridge 1e-6) over a wider bandwidth (refine_neighbours 40, cap 4 r; robust
  // noise test at 0.999 as LocalAffine). Measured in docs/emdq.md "Rigid preset": F1 >= USAC_MAGSAC
  // on graf 1->2, 1->3, adam, city and boat and on the two tissue pairs; not on graf 1->4 nor on the
  // non-planar kampa pair. The local consensus (refine_consensus_samples) is not enabled: measured
  // with Rigid() (docs/emdq.md "Local consensus"), it lifts graf 1->4 but loses graf 1->2, adam,
  // kampa and the tissue pairs.
  static EmdqOptions Rigid();

  // Names the first bad field, e.g. "EmdqOptions.threshold_px = -1: must be > 0".
  Status Validate() const;
};

struct NRSLAM_EXPORT EmdqResult {
  int dims = 2;                            // 2 or 3
  std::vector<std::uint8_t> inlier;        // mask_EMDQ: p > 0.5 and e^2 < Hd^2 (or the refined decision)
  std::vector<std::uint8_t> r1p_inlier;    // mask after R1P-RANSAC
  std::vector<double> p;                   // posterior inlier probability
  std::vector<double> error2;              // e_m^2: squared leave-one-out residual (px^2 or m^2)
  std::vector<double> error2_normalised;   // e_m^2 / H^2 (unit-free)
  std::vector<EmdqDualQuaternion> dq;      // per match, anchored (mu W(dq, x2) = x1)
  std::vector<double> mu;                  // per-match scale
  int num_inliers = 0;
  // Local affine refinement (EmdqOptions::refine_iterations > 0; empty otherwise): its posterior,
  // squared leave-one-out residual, final sigma^2 and iterations run. `inlier` is then its decision.
  std::vector<double> refined_p;
  std::vector<double> refined_error2;
  double refined_sigma2 = 0;
  double refined_noise_sigma2 = 0;        // per-axis noise variance s_n^2 of the noise test
  std::vector<double> refined_leverage;   // sum_j l_j^2 of each leave-one-out prediction
  int refine_iterations = 0;
  // Matches re-admitted by the epipolar test (refine_epipolar_confidence); -1: skipped, the inliers
  // fit one homography; 0 otherwise.
  int epipolar_readmitted = 0;
  int num_r1p_inliers = 0;
  double r1p_ratio = 0;
  int r1p_trials = 0;                      // trials actually scored
  int iterations = 0;                      // EM iterations run
  bool converged = false;                  // stopped by the tolerance, not the iteration cap
  double sigma2 = 0;                       // final mixture variance
  double gamma = 0;                        // final inlier ratio (clamped)
  // Parameters in effect (after the scale rules).
  double scale = 1;                        // 2D scale factor, or the 3D scene size s (metres)
  double threshold = 0;                    // H
  double kernel_radius = 0;                // r
  double outlier_density = 0;              // a
  // Where it ran: kCpu, or kCuda (R1P trial scoring, the EM loop and field queries on the device;
  // the kNN graph and the sequential R1P accept/stop bookkeeping on the host).
  BackendKind backend = BackendKind::kCpu;
};

// One field evaluation at an X2 point.
struct EmdqFieldSample {
  Eigen::Vector3d x_mapped = Eigen::Vector3d::Zero();  // mu W(dq, x): the point in X1 coordinates (z = 0 in 2D)
  EmdqDualQuaternion dq{1, 0, 0, 0, 0, 0, 0, 0};         // blended, r normalised to unit length
  double mu = 1;
  double uncertainty = 0;  // sigma^2(x) (px^2 or m^2)
};

class NRSLAM_EXPORT Emdq {
 public:
  Emdq();
  ~Emdq();
  Emdq(Emdq&&) noexcept;
  Emdq& operator=(Emdq&&) noexcept;
  Emdq(const Emdq&) = delete;
  Emdq& operator=(const Emdq&) = delete;

  // Errors: empty context, invalid options. On a CUDA context R1P trial scoring (all trials in one
  // launch), the EM loop (one persistent kernel) and field queries run on the device; the kNN graph
  // (kd-tree) and the sequential R1P accept/stop bookkeeping stay on the host.
  static Expected<Emdq> Create(const Context& ctx, const EmdqOptions& options = {});

  // Runs EMDQ on matches (x1[i], x2[i]). Errors (kInvalidArgument): size mismatch, fewer matches than
  // options.min_inliers, non-finite coordinates (index named), all points identical (zero extent).
  // kNotConverged: no consistent motion (R1P inlier ratio below options.min_r1p_ratio, e.g. 100 %
  // outliers). On success the result is kept for field queries.
  Expected<EmdqResult> Compute2D(std::span<const Eigen::Vector2d> x1, std::span<const Eigen::Vector2d> x2);
  Expected<EmdqResult> Compute3D(std::span<const Eigen::Vector3d> x1, std::span<const Eigen::Vector3d> x2);

  // The field at X2 points (2D: z ignored). kFailedPrecondition before a successful Compute;
  // kInvalidArgument on non-finite queries (index named).
  Expected<std::vector<EmdqFieldSample>> EvaluateField(std::span<const Eigen::Vector3d> x) const;
  Expected<std::vector<EmdqFieldSample>> EvaluateField2D(std::span<const Eigen::Vector2d> x) const;

  const EmdqOptions& options() const;
  const Context& context() const;

  class Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam
