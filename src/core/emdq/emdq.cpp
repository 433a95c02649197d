#include "nrslam/emdq/emdq.hpp"

#include <Eigen/Dense>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <memory>
#include <mutex>
#include <random>
#include <sstream>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "backends/emdq_ops.hpp"
#include "nrslam/config.hpp"
#include "context_impl.hpp"
#include "emdq/emdq_kernels.hpp"
#include "emdq/fast_exp.hpp"
#include "emdq/grid_knn.hpp"
#include "emdq/kdtree.hpp"
#include "env_flag.hpp"
#include "validate.hpp"

namespace nrslam {

namespace ke = kernels::emdq;

std::string_view ToString(EmdqNormaliser n) {
  switch (n) {
    case EmdqNormaliser::kGaussianDOver2: return "gaussian_d_over_2";
    case EmdqNormaliser::kAuthorsCpp: return "authors_cpp";
  }
  return "unknown";
}

std::string_view ToString(EmdqRefineModel m) {
  switch (m) {
    case EmdqRefineModel::kAffine: return "affine";
    case EmdqRefineModel::kProjective: return "projective";
  }
  return "unknown";
}

EmdqOptions EmdqOptions::AuthorsCpp() {
  EmdqOptions o;
  o.normaliser = EmdqNormaliser::kAuthorsCpp;
  o.align_signs = false;
  o.outlier_density_rel_3d = 20;
  return o;
}

EmdqOptions EmdqOptions::LocalAffine() {
  EmdqOptions o;
  o.r1p_distance_tolerance = 0.05;
  o.refine_iterations = 10;
  o.refine_neighbours = 10;
  o.refine_ridge = 1e-3;
  o.refine_require_em = false;
  o.refine_confidence = 0.999;
  o.refine_robust_noise = true;
  return o;
}

EmdqOptions EmdqOptions::Rigid() {
  EmdqOptions o = LocalAffine();
  o.refine_model = EmdqRefineModel::kProjective;
  o.refine_neighbours = 40;
  o.refine_bandwidth_cap = 4.0;
  o.refine_projective_ridge = 1e-6;
  return o;
}

EmdqOptions EmdqOptions::AuthorsMatlab() {
  EmdqOptions o;
  o.scale_ref_width = 800;
  o.scale_ref_height = 600;
  o.min_inliers = 5;
  o.check_scale = false;
  o.weight_by_r1p_mask = true;
  o.neighbours = 30;
  o.align_signs = false;
  o.outlier_density_rel_3d = 20;
  return o;
}

Status EmdqOptions::Validate() const {
  constexpr const char* kOwner = "EmdqOptions";
  NRSLAM_OPTION_FINITE(kOwner, scale);
  NRSLAM_OPTION_GE(kOwner, scale, 0);
  NRSLAM_OPTION_GE(kOwner, image_width, 0);
  NRSLAM_OPTION_GE(kOwner, image_height, 0);
  NRSLAM_OPTION_GT(kOwner, scale_ref_width, 0);
  NRSLAM_OPTION_GT(kOwner, scale_ref_height, 0);
  NRSLAM_OPTION_GT(kOwner, threshold_px, 0);
  NRSLAM_OPTION_FINITE(kOwner, threshold_px);
  NRSLAM_OPTION_FINITE(kOwner, decision_threshold_px);
  NRSLAM_OPTION_GE(kOwner, decision_threshold_px, 0);
  NRSLAM_OPTION_FINITE(kOwner, decision_threshold_rel_3d);
  NRSLAM_OPTION_GE(kOwner, decision_threshold_rel_3d, 0);
  NRSLAM_OPTION_GT(kOwner, kernel_radius_px, 0);
  NRSLAM_OPTION_FINITE(kOwner, kernel_radius_px);
  NRSLAM_OPTION_GT(kOwner, outlier_density_px, 0);
  NRSLAM_OPTION_GT(kOwner, field_beta_px, 0);
  NRSLAM_OPTION_FINITE(kOwner, scale_3d);
  NRSLAM_OPTION_GE(kOwner, scale_3d, 0);
  NRSLAM_OPTION_GT(kOwner, threshold_rel_3d, 0);
  NRSLAM_OPTION_GT(kOwner, kernel_radius_rel_3d, 0);
  NRSLAM_OPTION_GT(kOwner, outlier_density_rel_3d, 0);
  NRSLAM_OPTION_GT(kOwner, field_beta_rel_3d, 0);
  NRSLAM_OPTION_GE(kOwner, max_r1p_trials, 1);
  NRSLAM_OPTION_GT(kOwner, r1p_confidence, 0);
  NRSLAM_OPTION_LT(kOwner, r1p_confidence, 1);
  NRSLAM_OPTION_GE(kOwner, irls_iterations, 1);
  NRSLAM_OPTION_GE(kOwner, min_inliers, 2);
  NRSLAM_OPTION_GT(kOwner, min_scale, 0);
  NRSLAM_CHECK_OPTION(kOwner, max_scale, max_scale > min_scale, "> min_scale");
  NRSLAM_OPTION_GE(kOwner, min_r1p_ratio, 0);
  NRSLAM_OPTION_LT(kOwner, min_r1p_ratio, 1);
  NRSLAM_OPTION_FINITE(kOwner, r1p_distance_tolerance);
  NRSLAM_OPTION_GE(kOwner, r1p_distance_tolerance, 0);
  NRSLAM_OPTION_FINITE(kOwner, r1p_support_radius_px);
  NRSLAM_OPTION_GE(kOwner, r1p_support_radius_px, 0);
  NRSLAM_OPTION_FINITE(kOwner, r1p_support_radius_rel_3d);
  NRSLAM_OPTION_GE(kOwner, r1p_support_radius_rel_3d, 0);
  NRSLAM_OPTION_GE(kOwner, r1p_min_local_inliers, 2);
  NRSLAM_OPTION_GE(kOwner, refine_iterations, 0);
  NRSLAM_OPTION_GE(kOwner, refine_neighbours, 0);
  NRSLAM_OPTION_FINITE(kOwner, refine_ridge);
  NRSLAM_OPTION_GE(kOwner, refine_ridge, 0);
  NRSLAM_OPTION_GE(kOwner, refine_confidence, 0);
  NRSLAM_OPTION_LT(kOwner, refine_confidence, 1);
  if (refine_model != EmdqRefineModel::kAffine && refine_model != EmdqRefineModel::kProjective)
    return InvalidArgument(detail::FieldMessage(kOwner, "refine_model", static_cast<int>(refine_model),
                                                "kAffine or kProjective"));
  NRSLAM_OPTION_FINITE(kOwner, refine_bandwidth_cap);
  NRSLAM_OPTION_GT(kOwner, refine_bandwidth_cap, 0);
  NRSLAM_OPTION_GE(kOwner, refine_epipolar_confidence, 0);
  NRSLAM_OPTION_FINITE(kOwner, refine_planar_factor);
  NRSLAM_OPTION_GE(kOwner, refine_planar_factor, 0);
  NRSLAM_OPTION_LT(kOwner, refine_epipolar_confidence, 1);
  NRSLAM_OPTION_FINITE(kOwner, refine_outlier_density_scale);
  NRSLAM_OPTION_GT(kOwner, refine_outlier_density_scale, 0);
  NRSLAM_OPTION_FINITE(kOwner, refine_projective_ridge);
  NRSLAM_OPTION_GE(kOwner, refine_projective_ridge, 0);
  NRSLAM_OPTION_GE(kOwner, refine_consensus_samples, 0);
  NRSLAM_OPTION_FINITE(kOwner, refine_consensus_confidence);
  NRSLAM_OPTION_GT(kOwner, refine_consensus_confidence, 0);
  NRSLAM_OPTION_LT(kOwner, refine_consensus_confidence, 1);
  NRSLAM_OPTION_FINITE(kOwner, refine_consensus_quantile);
  NRSLAM_OPTION_GT(kOwner, refine_consensus_quantile, 0);
  NRSLAM_OPTION_LT(kOwner, refine_consensus_quantile, 1);
  NRSLAM_OPTION_GE(kOwner, neighbours, 1);
  NRSLAM_OPTION_GE(kOwner, max_iterations, 1);
  NRSLAM_OPTION_GE(kOwner, stop_tolerance, 0);
  NRSLAM_OPTION_GE(kOwner, p_floor, 0);
  NRSLAM_OPTION_LT(kOwner, p_floor, 0.5);
  NRSLAM_OPTION_GT(kOwner, gamma_min, 0);
  NRSLAM_CHECK_OPTION(kOwner, gamma_max, gamma_max >= gamma_min && gamma_max < 1, ">= gamma_min and < 1");
  NRSLAM_OPTION_GE(kOwner, field_neighbours, 1);
  NRSLAM_OPTION_GE(kOwner, uncertainty_neighbours, 1);
  return Status::Ok();
}

// ---- implementation -----------------------------------------------------------------------------

class Emdq::Impl {
 public:
  Context ctx;
  EmdqOptions opt;
  bool have_result = false;
  int dims = 2;
  double scale = 1;       // 2D scale or 3D scene size
  double beta2 = 0;       // field kernel
  // Uncertainty e^2 + unc_mult * exp(0.003 d^2 / unc_len2): 2D (authors) 1 and scale^2;
  // 3D u^2 and u^2 with u = H / threshold_px (the frame's length per "pixel").
  double unc_mult = 1, unc_len2 = 1;
  std::vector<ke::V3> x2;
  std::vector<ke::V3> x2_inliers;
  std::vector<std::int32_t> inlier_ids;
  std::vector<ke::Dq> dq;
  std::vector<double> mu, err2;
  // Field kd-trees over all X2 points and over the inliers' X2 points, built on the first CPU field
  // query after a Compute (mismatch removal alone does not need them).
  mutable emdq_detail::KdTree tree_all, tree_inl;
  mutable bool trees_ready = false;
  mutable std::mutex trees_mutex;
  void EnsureTrees() const {
    std::lock_guard<std::mutex> lock(trees_mutex);
    if (trees_ready) return;
    tree_all.Build(x2.data(), x2.size(), dims);
    tree_inl.Build(x2_inliers.data(), x2_inliers.size(), dims);
    trees_ready = true;
  }

  Expected<EmdqResult> Run(std::vector<ke::V3> p1, std::vector<ke::V3> p2, int d);
};

namespace {

constexpr double kBigDistance = 1e8;

Status CheckInputs(const std::vector<ke::V3>& a, const std::vector<ke::V3>& b, int min_n, int dims) {
  if (a.size() != b.size())
    return InvalidArgument("Emdq: x1 has " + std::to_string(a.size()) + " points but x2 has " +
                           std::to_string(b.size()));
  if (static_cast<int>(a.size()) < min_n)
    return InvalidArgument("Emdq: " + std::to_string(a.size()) + " match(es), fewer than the minimum " +
                           std::to_string(min_n) + " (EmdqOptions.min_inliers)");
  for (std::size_t i = 0; i < a.size(); ++i) {
    const bool fa = std::isfinite(a[i].x) && std::isfinite(a[i].y) && std::isfinite(a[i].z);
    const bool fb = std::isfinite(b[i].x) && std::isfinite(b[i].y) && std::isfinite(b[i].z);
    if (!fa || !fb)
      return InvalidArgument("Emdq: match " + std::to_string(i) + " has non-finite coordinates in " +
                             (fa ? "x2" : "x1"));
  }
  auto extent = [&](const std::vector<ke::V3>& v) {
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    for (const auto& p : v) {
      const double c[3] = {p.x, p.y, p.z};
      for (int k = 0; k < 3; ++k) {
        lo[k] = std::min(lo[k], c[k]);
        hi[k] = std::max(hi[k], c[k]);
      }
    }
    double e = 0;
    for (int k = 0; k < dims; ++k) e = std::max(e, hi[k] - lo[k]);
    return e;
  };
  if (extent(a) <= 0) return InvalidArgument("Emdq: all x1 points are identical (zero extent)");
  if (extent(b) <= 0) return InvalidArgument("Emdq: all x2 points are identical (zero extent)");
  return Status::Ok();
}

ke::V3 Rot(const double* R, ke::V3 v) {
  return {R[0] * v.x + R[1] * v.y + R[2] * v.z, R[3] * v.x + R[4] * v.y + R[5] * v.z,
          R[6] * v.x + R[7] * v.y + R[8] * v.z};
}

// Quantile of the chi-square distribution with 2 or 3 degrees of freedom.
double ChiSquareQuantile(int dof, double c) {
  if (dof == 2) return -2.0 * std::log(1.0 - c);
  auto cdf = [](double x) { return std::erf(std::sqrt(x / 2)) - std::sqrt(2 * x / M_PI) * std::exp(-x / 2); };
  double lo = 0, hi = 200;
  for (int k = 0; k < 100; ++k) {
    const double m = 0.5 * (lo + hi);
    (cdf(m) < c ? lo : hi) = m;
  }
  return 0.5 * (lo + hi);
}

// std::clamp(v, 1e-8, 1.0) without a branch (v = H / d > 0 is never NaN here; inliers and outliers
// alternate unpredictably, so the branches of std::clamp mispredict).
inline double ClampWeight(double v) {
#if defined(__SSE2__)
  return _mm_cvtsd_f64(_mm_min_sd(_mm_max_sd(_mm_set_sd(v), _mm_set_sd(1e-8)), _mm_set_sd(1.0)));
#else
  return std::clamp(v, 1e-8, 1.0);
#endif
}

// The weighted cross-covariance A_rc = sum_j ww_j a_r b_c of an IRLS pass, in scalars (an array
// is kept in memory by the compiler here), summed in match order, and the rotation fitted to it.
template <int D>
struct CrossCovariance {
  double A0 = 0, A1 = 0, A2 = 0, A3 = 0, A4 = 0, A5 = 0, A6 = 0, A7 = 0, A8 = 0;
  void Add(double ww, const ke::V3& a, const ke::V3& b) {
    const double wx = ww * a.x, wy = ww * a.y;
    A0 += wx * b.x;
    A1 += wx * b.y;
    A3 += wy * b.x;
    A4 += wy * b.y;
    if (D == 3) {
      const double wz = ww * a.z;
      A2 += wx * b.z;
      A5 += wy * b.z;
      A6 += wz * b.x;
      A7 += wz * b.y;
      A8 += wz * b.z;
    }
  }
  void FitRotation(double* R) const {
    const double A[9] = {A0, A1, A2, A3, A4, A5, A6, A7, A8};
    if (D == 2)
      ke::FitRotation2D(A, R);
    else
      ke::FitRotationHorn(A, R);
  }
};

// One re-weighted pass of an R1P trial: residuals d_j = |s1_j - m R s2_j| (kappa-scaled; 1e8 outside
// the support window), then R (FitRotation2D / Horn) and m refitted with weights clamp(H / d_j)^2.
// n1, n2: |s1_j|^2, |s2_j|^2. kGeneral = false: no support window and kappa = 0 (the default), and
// with D = 2 the terms that are exactly zero in the plane (z, R's third row/column) are skipped: the
// same sums in the same order as the general path.
template <int D, bool kGeneral>
void IrlsPass(int n, const ke::V3* s1, const ke::V3* s2, const double* n1, const double* n2, const std::uint8_t* local,
              double rho2, double kappa, double H, double& m, double* R, double* dist) {
  double num = 0, den = 0;
  CrossCovariance<D> A;
  const double R0 = R[0], R1 = R[1], R2 = R[2], R3 = R[3], R4 = R[4], R5 = R[5], R6 = R[6], R7 = R[7], R8 = R[8];
  for (int j = 0; j < n; ++j) {
    if (kGeneral && rho2 > 0 && !local[j]) {
      dist[j] = kBigDistance;  // outside the support window: neither fitted nor counted
      continue;
    }
    const ke::V3 a = s1[j], b = s2[j];
    double dj;
    if (D == 2) {
      const double ex = a.x - m * (R0 * b.x + R1 * b.y), ey = a.y - m * (R3 * b.x + R4 * b.y);
      dj = std::sqrt(ex * ex + ey * ey);
    } else {
      const double rx = R0 * b.x + R1 * b.y + R2 * b.z, ry = R3 * b.x + R4 * b.y + R5 * b.z,
                   rz = R6 * b.x + R7 * b.y + R8 * b.z;
      const double ex = a.x - m * rx, ey = a.y - m * ry, ez = a.z - m * rz;
      dj = std::sqrt(ex * ex + ey * ey + ez * ez);
    }
    if (kGeneral && kappa > 0) dj *= H / (H + kappa * std::sqrt(n2[j]));
    dist[j] = dj;
    const double w = dj > 0 ? ClampWeight(H / dj) : 1.0;
    const double ww = w * w;
    num += ww * n1[j];
    den += ww * n2[j];
    A.Add(ww, a, b);
  }
  A.FitRotation(R);
  m = den > 0 ? std::sqrt(num / den) : 1.0;
}

#if defined(__SSE2__)
// IrlsPass<D, false> with two matches per SSE2 register for the element-wise part (residual, sqrt,
// weight, products; each lane rounds exactly as the scalar code) and the sums accumulated lane 0
// then lane 1, i.e. in the same order as IrlsPass: bitwise the same result.
// kFit = false (the last pass): residuals and the new m only; R is refitted by FitFromDistances once
// the trial passes its checks (most trials do not), from the same weights in the same order.
template <int D, bool kFit = true>
void IrlsPassPacked(int n, const ke::V3* s1, const ke::V3* s2, const double* n1, const double* n2, double H,
                    double& m, double* R, double* dist) {
  double num = 0, den = 0;
  CrossCovariance<D> A;
  const __m128d r0 = _mm_set1_pd(R[0]), r1 = _mm_set1_pd(R[1]), r2 = _mm_set1_pd(R[2]), r3 = _mm_set1_pd(R[3]),
                r4 = _mm_set1_pd(R[4]), r5 = _mm_set1_pd(R[5]), r6 = _mm_set1_pd(R[6]), r7 = _mm_set1_pd(R[7]),
                r8 = _mm_set1_pd(R[8]);
  const __m128d vm = _mm_set1_pd(m), vh = _mm_set1_pd(H), lo = _mm_set1_pd(1e-8), one = _mm_set1_pd(1.0),
                zero = _mm_setzero_pd();
  auto add2 = [](double& acc, __m128d v) {
    acc += _mm_cvtsd_f64(v);
    acc += _mm_cvtsd_f64(_mm_unpackhi_pd(v, v));
  };
  int j = 0;
  for (; j + 1 < n; j += 2) {
    const __m128d a0 = _mm_loadu_pd(&s1[j].x), a1 = _mm_loadu_pd(&s1[j + 1].x);
    const __m128d b0 = _mm_loadu_pd(&s2[j].x), b1 = _mm_loadu_pd(&s2[j + 1].x);
    const __m128d ax = _mm_unpacklo_pd(a0, a1), ay = _mm_unpackhi_pd(a0, a1);
    const __m128d bx = _mm_unpacklo_pd(b0, b1), by = _mm_unpackhi_pd(b0, b1);
    __m128d d2, az, bz;
    if (D == 2) {
      const __m128d ex = _mm_sub_pd(ax, _mm_mul_pd(vm, _mm_add_pd(_mm_mul_pd(r0, bx), _mm_mul_pd(r1, by))));
      const __m128d ey = _mm_sub_pd(ay, _mm_mul_pd(vm, _mm_add_pd(_mm_mul_pd(r3, bx), _mm_mul_pd(r4, by))));
      d2 = _mm_add_pd(_mm_mul_pd(ex, ex), _mm_mul_pd(ey, ey));
    } else {
      az = _mm_set_pd(s1[j + 1].z, s1[j].z);
      bz = _mm_set_pd(s2[j + 1].z, s2[j].z);
      const __m128d rx = _mm_add_pd(_mm_add_pd(_mm_mul_pd(r0, bx), _mm_mul_pd(r1, by)), _mm_mul_pd(r2, bz));
      const __m128d ry = _mm_add_pd(_mm_add_pd(_mm_mul_pd(r3, bx), _mm_mul_pd(r4, by)), _mm_mul_pd(r5, bz));
      const __m128d rz = _mm_add_pd(_mm_add_pd(_mm_mul_pd(r6, bx), _mm_mul_pd(r7, by)), _mm_mul_pd(r8, bz));
      const __m128d ex = _mm_sub_pd(ax, _mm_mul_pd(vm, rx)), ey = _mm_sub_pd(ay, _mm_mul_pd(vm, ry)),
                    ez = _mm_sub_pd(az, _mm_mul_pd(vm, rz));
      d2 = _mm_add_pd(_mm_add_pd(_mm_mul_pd(ex, ex), _mm_mul_pd(ey, ey)), _mm_mul_pd(ez, ez));
    }
    const __m128d dj = _mm_sqrt_pd(d2);
    _mm_storeu_pd(dist + j, dj);
    // w = dj > 0 ? clamp(H / dj, 1e-8, 1) : 1 (the mask is false for NaN, as the scalar test).
    const __m128d wc = _mm_min_pd(_mm_max_pd(_mm_div_pd(vh, dj), lo), one);
    const __m128d pos = _mm_cmpgt_pd(dj, zero);
    const __m128d w = _mm_or_pd(_mm_and_pd(pos, wc), _mm_andnot_pd(pos, one));
    const __m128d ww = _mm_mul_pd(w, w);
    add2(num, _mm_mul_pd(ww, _mm_loadu_pd(n1 + j)));
    add2(den, _mm_mul_pd(ww, _mm_loadu_pd(n2 + j)));
    if (!kFit) continue;
    const __m128d wx = _mm_mul_pd(ww, ax), wy = _mm_mul_pd(ww, ay);
    add2(A.A0, _mm_mul_pd(wx, bx));
    add2(A.A1, _mm_mul_pd(wx, by));
    add2(A.A3, _mm_mul_pd(wy, bx));
    add2(A.A4, _mm_mul_pd(wy, by));
    if (D == 3) {
      const __m128d wz = _mm_mul_pd(ww, az);
      add2(A.A2, _mm_mul_pd(wx, bz));
      add2(A.A5, _mm_mul_pd(wy, bz));
      add2(A.A6, _mm_mul_pd(wz, bx));
      add2(A.A7, _mm_mul_pd(wz, by));
      add2(A.A8, _mm_mul_pd(wz, bz));
    }
  }
  for (; j < n; ++j) {  // odd tail: the scalar element
    const ke::V3 a = s1[j], b = s2[j];
    double dj;
    if (D == 2) {
      const double ex = a.x - m * (R[0] * b.x + R[1] * b.y), ey = a.y - m * (R[3] * b.x + R[4] * b.y);
      dj = std::sqrt(ex * ex + ey * ey);
    } else {
      const double rx = R[0] * b.x + R[1] * b.y + R[2] * b.z, ry = R[3] * b.x + R[4] * b.y + R[5] * b.z,
                   rz = R[6] * b.x + R[7] * b.y + R[8] * b.z;
      const double ex = a.x - m * rx, ey = a.y - m * ry, ez = a.z - m * rz;
      dj = std::sqrt(ex * ex + ey * ey + ez * ez);
    }
    dist[j] = dj;
    const double w = dj > 0 ? ClampWeight(H / dj) : 1.0;
    const double ww = w * w;
    num += ww * n1[j];
    den += ww * n2[j];
    if (!kFit) continue;
    A.Add(ww, a, b);
  }
  if (kFit) A.FitRotation(R);
  m = den > 0 ? std::sqrt(num / den) : 1.0;
}
#endif

// The rotation refit of an IRLS pass from its residuals d_j (the weights recomputed from them, the
// cross-covariance summed in the same order): the R that IrlsPass / IrlsPassPacked<D, true> give.
template <int D>
void FitFromDistances(int n, const ke::V3* s1, const ke::V3* s2, const double* dist, double H, double* R) {
  CrossCovariance<D> A;
  for (int j = 0; j < n; ++j) {
    const double dj = dist[j];
    const double w = dj > 0 ? ClampWeight(H / dj) : 1.0;
    A.Add(w * w, s1[j], s2[j]);
  }
  A.FitRotation(R);
}

struct RefineArgs {
  int n = 0, m2 = 0, m_nb = 0, dims = 2;
  const ke::V3* x1 = nullptr;
  const ke::V3* x2 = nullptr;
  const std::int32_t* nb_ids = nullptr;
  const double* nb_d2 = nullptr;
  const double* p_em = nullptr;
  const double* e2_em = nullptr;
  const ke::Dq* dq = nullptr;
  const double* mu = nullptr;
  double H2 = 1, r2 = 1, outlier_density = 1e-5, sigma2 = 1, gamma = 0.5;
  bool authors = false;
};

// Leave-one-out local homography of match i (EmdqRefineModel::kProjective, 2D): in coordinates
// centred at match i and divided by the bandwidth h (u = (x2_j - x2_i) / h, v = (x1_j - x1_i) / h),
// v ~ (A u + b) / (1 + c^T u) fitted linearly (inhomogeneous DLT, h33 = 1: the denominator is 1 at
// the predicted point), weights w_j / W, then once more with the weights divided by (1 + c^T u_j)^2
// (the algebraic residual is the geometric one times the denominator). Ridges: refine_ridge on A
// toward the EM similarity A0 (as the affine fit), refine_projective_ridge on c toward 0. The
// prediction at u = 0 is b, so e^2 = h^2 |b|^2; the variance factor is the mean over the two axes of
// sum_k l_k^2, l_k the equivalent kernel of b over the 2n observation rows. Returns false (the caller
// keeps the affine fit) with fewer than 8 effective neighbours, a non-finite solve, or a denominator
// <= 0.25 at a weighted neighbour.
bool FitProjective2D(const RefineArgs& a, const EmdqOptions& opt, int i, const std::int32_t* ids, const double* w,
                     double h2, const Eigen::Matrix3d& A0, double* e2_out, double* lev_out) {
  using M8 = Eigen::Matrix<double, 8, 8>;
  using V8 = Eigen::Matrix<double, 8, 1>;
  double W = 0, W2 = 0;
  for (int t = 0; t < a.m2; ++t)
    if (w[t] > 0) {
      W += w[t];
      W2 += w[t] * w[t];
    }
  if (!(W > 1e-300) || W * W < 8 * W2) return false;
  const double inv = 1.0 / std::sqrt(h2);
  const ke::V3 x1i = a.x1[i], x2i = a.x2[i];
  // One ridge for A and c: A and c are nearly collinear regressors (-v u^T ~ -(A u) u^T), so a ridge on
  // A alone moves the fit along that direction (a 1e-3 ridge costs tens of px at the strong end of a
  // perspective), hence a small default.
  const double lam_a = opt.refine_projective_ridge + 1e-12, lam_c = lam_a;
  V8 th = V8::Zero(), th_w = V8::Zero();  // th_w: the solution whose denominators weight the pass
  M8 M;
  V8 rhs;
  Eigen::LDLT<M8> ldlt;
  auto rows = [&](int t, const V8& tw, V8& rx, V8& ry, double& vx, double& vy, double& wt) {
    const int j = ids[t];
    const double ux = (a.x2[j].x - x2i.x) * inv, uy = (a.x2[j].y - x2i.y) * inv;
    vx = (a.x1[j].x - x1i.x) * inv;
    vy = (a.x1[j].y - x1i.y) * inv;
    rx << ux, uy, 1, 0, 0, 0, -vx * ux, -vx * uy;
    ry << 0, 0, 0, ux, uy, 1, -vy * ux, -vy * uy;
    const double den = 1 + tw[6] * ux + tw[7] * uy;
    wt = w[t] / W / (den * den);
    return den;
  };
  V8 rx, ry;
  double vx, vy, wt;
  for (int pass = 0; pass < 2; ++pass) {
    th_w = th;
    M.setZero();
    rhs.setZero();
    for (int t = 0; t < a.m2; ++t) {
      if (!(w[t] > 0)) continue;
      const double den = rows(t, th_w, rx, ry, vx, vy, wt);
      if (!(den > 0.25)) {
        if (w[t] > 1e-9 * W) return false;
        continue;
      }
      M.noalias() += wt * (rx * rx.transpose() + ry * ry.transpose());
      rhs.noalias() += wt * (vx * rx + vy * ry);
    }
    for (int k : {0, 1, 3, 4}) M(k, k) += lam_a;
    rhs(0) += lam_a * A0(0, 0);
    rhs(1) += lam_a * A0(0, 1);
    rhs(3) += lam_a * A0(1, 0);
    rhs(4) += lam_a * A0(1, 1);
    M(6, 6) += lam_c;
    M(7, 7) += lam_c;
    M(2, 2) += 1e-12;
    M(5, 5) += 1e-12;
    ldlt.compute(M);
    if (ldlt.info() != Eigen::Success) return false;
    th = ldlt.solve(rhs);
    if (!th.allFinite()) return false;
  }
  // The final fit's horizon must not cross a weighted neighbour.
  for (int t = 0; t < a.m2; ++t) {
    if (!(w[t] > 1e-9 * W)) continue;
    const int j = ids[t];
    const double den = 1 + th[6] * (a.x2[j].x - x2i.x) * inv + th[7] * (a.x2[j].y - x2i.y) * inv;
    if (!(den > 0.25)) return false;
  }
  V8 e = V8::Zero();
  e[2] = 1;
  const V8 g1 = ldlt.solve(e);
  e[2] = 0;
  e[5] = 1;
  const V8 g2 = ldlt.solve(e);
  double s1 = 0, s2 = 0;
  for (int t = 0; t < a.m2; ++t) {
    if (!(w[t] > 0)) continue;
    const double den = rows(t, th_w, rx, ry, vx, vy, wt);
    if (!(den > 0.25)) continue;
    const double l1x = wt * g1.dot(rx), l1y = wt * g1.dot(ry), l2x = wt * g2.dot(rx), l2y = wt * g2.dot(ry);
    s1 += l1x * l1x + l1y * l1y;
    s2 += l2x * l2x + l2y * l2y;
  }
  const double e2 = h2 * (th[2] * th[2] + th[5] * th[5]), lev = 0.5 * (s1 + s2);
  if (!std::isfinite(e2) || !std::isfinite(lev)) return false;
  *e2_out = e2;
  *lev_out = lev;
  return true;
}

// ---- Local consensus of the refinement (EmdqOptions::refine_consensus_samples) ---------------------

// SplitMix64: a small portable generator, so the consensus samples are the same on every platform
// for a given seed.
inline std::uint64_t SplitMix64(std::uint64_t& s) {
  std::uint64_t z = (s += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// Per-thread scratch of LocalConsensus (sized once per block of matches).
struct ConsensusScratch {
  std::vector<int> stamp, pos;     // per match id: last match i that listed it, its candidate index
  std::vector<int> cid, pool;      // candidate ids; candidate indices eligible for sampling
  std::vector<double> e2;          // pool residuals of one sample's model
  std::vector<int> set;            // a consensus set (candidate indices)
  std::vector<double> cu, cv;      // normalised coordinates, 3 per candidate
  std::vector<std::uint8_t> in, best_in;
  explicit ConsensusScratch(int n) : stamp(n, -1), pos(n, 0) {}
};

// Minimal-sample model of the local consensus, in the refinement's normalised coordinates centred at
// match i (u = (x2_j - x2_i) / h, v = (x1_j - x1_i) / h). Projective (2D): v = (A u + b) / (1 + c^T u),
// th = [A00 A01 b0 A10 A11 b1 c0 c1], from 4 correspondences. Affine: v = A u + b from D + 1.
struct LocalModel {
  double th[12] = {};
  bool projective = false;
  int dims = 2;
  // Squared residual |v - model(u)|^2 (normalised units); +inf where the denominator is <= 0.25 (as
  // the projective least-squares fit, the model's horizon must not come near the point).
  double Residual2(const double* u, const double* v) const {
    if (projective) {
      const double den = 1 + th[6] * u[0] + th[7] * u[1];
      if (!(den > 0.25)) return std::numeric_limits<double>::infinity();
      const double px = (th[0] * u[0] + th[1] * u[1] + th[2]) / den, py = (th[3] * u[0] + th[4] * u[1] + th[5]) / den;
      return (v[0] - px) * (v[0] - px) + (v[1] - py) * (v[1] - py);
    }
    double e2 = 0;
    for (int r = 0; r < dims; ++r) {
      const double* t = th + 4 * r;
      double pr = t[3];
      for (int c = 0; c < dims; ++c) pr += t[c] * u[c];
      e2 += (v[r] - pr) * (v[r] - pr);
    }
    return e2;
  }
  // Unweighted least-squares fit to m correspondences (the projective one linear, as the DLT);
  // false when singular.
  bool FitLeastSquares(const int* set, int m, const double* cu, const double* cv) {
    if (projective) {
      Eigen::Matrix<double, 8, 8> M = Eigen::Matrix<double, 8, 8>::Zero();
      Eigen::Matrix<double, 8, 1> r = Eigen::Matrix<double, 8, 1>::Zero(), rx, ry;
      for (int k = 0; k < m; ++k) {
        const double *u = cu + 3 * set[k], *v = cv + 3 * set[k];
        rx << u[0], u[1], 1, 0, 0, 0, -v[0] * u[0], -v[0] * u[1];
        ry << 0, 0, 0, u[0], u[1], 1, -v[1] * u[0], -v[1] * u[1];
        M.noalias() += rx * rx.transpose() + ry * ry.transpose();
        r.noalias() += v[0] * rx + v[1] * ry;
      }
      Eigen::LDLT<Eigen::Matrix<double, 8, 8>> ldlt(M);
      if (ldlt.info() != Eigen::Success) return false;
      const Eigen::Matrix<double, 8, 1> x = ldlt.solve(r);
      if (!x.allFinite()) return false;
      for (int k = 0; k < 8; ++k) th[k] = x(k);
      return true;
    }
    Eigen::Matrix4d M = Eigen::Matrix4d::Zero();
    Eigen::Matrix<double, 4, 3> r = Eigen::Matrix<double, 4, 3>::Zero();
    for (int k = 0; k < m; ++k) {
      const double *u = cu + 3 * set[k], *v = cv + 3 * set[k];
      const Eigen::Vector4d x(u[0], u[1], dims == 3 ? u[2] : 0.0, 1.0);
      M.noalias() += x * x.transpose();
      for (int c = 0; c < dims; ++c) r.col(c).noalias() += v[c] * x;
    }
    if (dims == 2) M(2, 2) = 1;  // z = 0: the 2D block only
    Eigen::LDLT<Eigen::Matrix4d> ldlt(M);
    if (ldlt.info() != Eigen::Success) return false;
    const Eigen::Matrix<double, 4, 3> x = ldlt.solve(r);
    if (!x.allFinite()) return false;
    for (int rr = 0; rr < dims; ++rr) {
      for (int c = 0; c < dims; ++c) th[4 * rr + c] = x(c, rr);
      th[4 * rr + 3] = x(3, rr);
    }
    return true;
  }
  // Exact fit through the sample (indices into cu / cv); false when the sample is degenerate.
  bool Fit(const int* s, const double* cu, const double* cv) {
    if (projective) {
      Eigen::Matrix<double, 8, 8> M;
      Eigen::Matrix<double, 8, 1> r;
      for (int k = 0; k < 4; ++k) {
        const double *u = cu + 3 * s[k], *v = cv + 3 * s[k];
        M.row(2 * k) << u[0], u[1], 1, 0, 0, 0, -v[0] * u[0], -v[0] * u[1];
        M.row(2 * k + 1) << 0, 0, 0, u[0], u[1], 1, -v[1] * u[0], -v[1] * u[1];
        r(2 * k) = v[0];
        r(2 * k + 1) = v[1];
      }
      // Partial pivoting: a degenerate sample (three collinear points) gives a non-finite or wild
      // model, which the quantile score does not select.
      const Eigen::Matrix<double, 8, 1> x = Eigen::PartialPivLU<Eigen::Matrix<double, 8, 8>>(M).solve(r);
      if (!x.allFinite()) return false;
      for (int k = 0; k < 8; ++k) th[k] = x(k);
      for (int k = 0; k < 4; ++k) {
        const double* u = cu + 3 * s[k];
        if (!(1 + th[6] * u[0] + th[7] * u[1] > 0.25)) return false;
      }
      return true;
    }
    const int m = dims + 1;
    Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 4, 4> M(m, m);
    Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 4, 3> r(m, dims);
    for (int k = 0; k < m; ++k) {
      const double *u = cu + 3 * s[k], *v = cv + 3 * s[k];
      for (int c = 0; c < dims; ++c) {
        M(k, c) = u[c];
        r(k, c) = v[c];
      }
      M(k, dims) = 1;
    }
    Eigen::FullPivLU<Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 4, 4>> lu(M);
    lu.setThreshold(1e-9);
    if (!lu.isInvertible()) return false;
    const Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 4, 3> x = lu.solve(r);
    if (!x.allFinite()) return false;
    for (int rr = 0; rr < dims; ++rr) {
      for (int c = 0; c < dims; ++c) th[4 * rr + c] = x(c, rr);
      th[4 * rr + 3] = x(dims, rr);
    }
    return true;
  }
};

// Local consensus of match i (leave-one-out: i is never a candidate). Candidates: i's graph
// neighbours with refinement weight w > 0 (a neighbour listed in both spaces counts once); sampling
// pool: the candidates that are current inliers (p > 0.5). max_samples minimal samples (4 for the
// homography, D + 1 for the affine) are drawn uniformly from the pool with the generator seeded by
// `seed`; each exact model is scored by the `quantile` order statistic of its squared residuals over
// the pool (least quantile of squares: no threshold needed, and robust while at least that fraction
// of the pool is consistent: a cluster of mismatches beside fewer true matches does not capture
// it when the true matches around it are more numerous). The best model's order statistic gives
// the local noise scale, per axis s^2 = (1 + 5 / (n_pool - sample))^2 e2_(q) / chi2_D(q) (with
// Rousseeuw's small-sample factor), and the consensus threshold tau^2 = chi2_tau s^2. Then up to
// three local optimisation steps: an unweighted least-squares fit of the same model to the
// consensus set {e^2 < tau^2} (all candidates), tau re-estimated from the median of that fit's
// residuals over its set, and the set taken again under the fit. The slots of
// candidates outside the final set get w = 0, so the weighted fit that follows (and predicts match
// i) uses the consensus set only. Returns false (w unchanged) when the pool has fewer than
// sample + 2 members, no sample gives a model, or the consensus set is smaller than sample + 2.
bool LocalConsensus(const RefineArgs& a, int i, const std::int32_t* ids, double* w, double h2, double chi2_tau,
                    double quantile, double chi2_q, bool projective, int max_samples, std::uint64_t seed,
                    const double* p_prev, ConsensusScratch& cs) {
  const int D = a.dims;
  const int s = projective ? 4 : D + 1;
  cs.cid.clear();
  cs.pool.clear();
  for (int t = 0; t < a.m2; ++t) {
    if (!(w[t] > 0)) continue;
    const int j = ids[t];
    if (cs.stamp[j] != i) {
      cs.stamp[j] = i;
      cs.pos[j] = static_cast<int>(cs.cid.size());
      cs.cid.push_back(j);
    }
  }
  const int nc = static_cast<int>(cs.cid.size());
  for (int c = 0; c < nc; ++c)
    if (p_prev[cs.cid[c]] > 0.5) cs.pool.push_back(c);
  const int np = static_cast<int>(cs.pool.size());
  if (np < s + 2) return false;
  const double inv = 1.0 / std::sqrt(h2);
  cs.cu.resize(3 * static_cast<std::size_t>(nc));
  cs.cv.resize(3 * static_cast<std::size_t>(nc));
  const ke::V3 x1i = a.x1[i], x2i = a.x2[i];
  for (int c = 0; c < nc; ++c) {
    const ke::V3 du = ke::Sub(a.x2[cs.cid[c]], x2i), dv = ke::Sub(a.x1[cs.cid[c]], x1i);
    cs.cu[3 * c] = du.x * inv;
    cs.cu[3 * c + 1] = du.y * inv;
    cs.cu[3 * c + 2] = du.z * inv;
    cs.cv[3 * c] = dv.x * inv;
    cs.cv[3 * c + 1] = dv.y * inv;
    cs.cv[3 * c + 2] = dv.z * inv;
  }
  const double small = 1 + 5.0 / (np - s);
  const double tau_per_med = chi2_tau * small * small / chi2_q;  // tau^2 = this x the quantile e^2
  LocalModel model, best;
  model.projective = best.projective = projective;
  model.dims = best.dims = D;
  double best_med = std::numeric_limits<double>::infinity();
  std::uint64_t rng = seed;
  int sample[4];
  const int half = std::min(np - 1, static_cast<int>(quantile * np));
  cs.e2.resize(np);
  for (int k = 0; k < max_samples; ++k) {
    // s distinct pool members, uniformly.
    for (int q = 0; q < s; ++q) {
      int c;
      bool dup;
      do {
        const unsigned __int128 x = static_cast<unsigned __int128>(SplitMix64(rng)) * static_cast<unsigned>(np);
        c = cs.pool[static_cast<int>(x >> 64)];
        dup = false;
        for (int r = 0; r < q; ++r) dup = dup || sample[r] == c;
      } while (dup);
      sample[q] = c;
    }
    if (!model.Fit(sample, cs.cu.data(), cs.cv.data())) continue;
    for (int q = 0; q < np; ++q) cs.e2[q] = model.Residual2(&cs.cu[3 * cs.pool[q]], &cs.cv[3 * cs.pool[q]]);
    std::nth_element(cs.e2.begin(), cs.e2.begin() + half, cs.e2.end());
    const double med = cs.e2[half];
    if (med < best_med) {
      best_med = med;
      best = model;
    }
  }
  if (!std::isfinite(best_med)) return false;
  // Threshold from the local scale (never below rounding: noise-free data give med ~ 0).
  double t2 = std::max(tau_per_med * best_med, 1e-12 * a.r2 / h2);
  auto consensus_of = [&](const LocalModel& m, std::vector<std::uint8_t>& in) {
    in.assign(nc, 0);
    int count = 0;
    for (int c = 0; c < nc; ++c) {
      in[c] = m.Residual2(&cs.cu[3 * c], &cs.cv[3 * c]) < t2;
      count += in[c];
    }
    return count;
  };
  int count = consensus_of(best, cs.best_in);
  if (count < s + 2) return false;
  // Local optimisation: least squares on the consensus set, then the threshold re-estimated from that
  // fit's residuals over its set (median, per axis / chi2_D median) and the set taken again, a few
  // times. Where the true matches' residuals are Gaussian and the mismatches lie beyond a gap the
  // set stays; where the residuals of one local model spread without a gap (a smooth non-rigid field
  // over the neighbourhood) the threshold grows with the set, so true neighbours are not dropped.
  const double chi2_half = D == 2 ? 1.3862943611198906 : 2.3659738843753377;
  for (int lo = 0; lo < 3; ++lo) {
    cs.set.clear();
    for (int c = 0; c < nc; ++c)
      if (cs.best_in[c]) cs.set.push_back(c);
    if (!model.FitLeastSquares(cs.set.data(), static_cast<int>(cs.set.size()), cs.cu.data(), cs.cv.data())) break;
    cs.e2.resize(cs.set.size());
    for (std::size_t q = 0; q < cs.set.size(); ++q)
      cs.e2[q] = model.Residual2(&cs.cu[3 * cs.set[q]], &cs.cv[3 * cs.set[q]]);
    const std::size_t mid = cs.e2.size() / 2;
    std::nth_element(cs.e2.begin(), cs.e2.begin() + mid, cs.e2.end());
    if (!std::isfinite(cs.e2[mid])) break;
    const double small_s = 1 + 5.0 / std::max<double>(1.0, static_cast<double>(cs.set.size()) - s);
    t2 = std::max(chi2_tau * small_s * small_s * cs.e2[mid] / chi2_half, 1e-12 * a.r2 / h2);
    const int c2 = consensus_of(model, cs.in);
    if (c2 < s + 2) break;
    std::swap(cs.in, cs.best_in);
    const bool same = c2 == count;
    count = c2;
    if (same && cs.in == cs.best_in) break;
  }
  for (int t = 0; t < a.m2; ++t)
    if (w[t] > 0 && !cs.best_in[cs.pos[ids[t]]]) w[t] = 0;
  return true;
}

// Host-side local affine refinement (EmdqOptions::refine_*): a second EM whose field model is the
// leave-one-out weighted least-squares affine map of each match's graph neighbours. Same code for
// both backends (it runs after the EM loop, on its downloaded results).
void RefineAffine(const Context& ctx, const EmdqOptions& opt, const RefineArgs& a, EmdqResult* res) {
  const int n = a.n;
  std::vector<double> p(a.p_em, a.p_em + n), p_prev(n), e2(n, 0.0), lev(n, 0.0);
  // The EM similarity mu_i R_i of each match (the ridge target), computed once.
  std::vector<Eigen::Matrix3d> A0(n);
  for (int i = 0; i < n; ++i) {
    double R[9];
    ke::RotationOf(a.dq[i].v, R);
    A0[i] << R[0], R[1], R[2], R[3], R[4], R[5], R[6], R[7], R[8];
    A0[i] *= a.mu[i];
  }
  double sigma2 = a.sigma2, gamma = a.gamma;
  const int k_bw = opt.refine_neighbours;
  const bool projective = opt.refine_model == EmdqRefineModel::kProjective && a.dims == 2;
  const double h2_max = a.r2 * opt.refine_bandwidth_cap * opt.refine_bandwidth_cap;
  // Local consensus (refine_consensus_samples > 0), in every iteration: each match's fit uses only the
  // consensus set of its neighbours (LocalConsensus), tau^2 = chi2_D(refine_consensus_confidence) x
  // the local scale.
  const bool consensus = opt.refine_consensus_samples > 0;
  const double chi2_cons = consensus ? ChiSquareQuantile(a.dims, opt.refine_consensus_confidence) : 0.0;
  const double chi2_q = consensus ? ChiSquareQuantile(a.dims, opt.refine_consensus_quantile) : 0.0;
  int it = 0;
  for (it = 1; it <= opt.refine_iterations; ++it) {
    std::copy(p.begin(), p.end(), p_prev.begin());
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, n, 64), [&](const tbb::blocked_range<int>& rg) {
        std::vector<double> cand, w(a.m2);
        std::unique_ptr<ConsensusScratch> cs;
        if (consensus) cs = std::make_unique<ConsensusScratch>(n);
        for (int i = rg.begin(); i < rg.end(); ++i) {
          const std::size_t off = static_cast<std::size_t>(i) * a.m2;
          const std::int32_t* ids = a.nb_ids + off;
          const double* d2 = a.nb_d2 + off;
          double h2 = h2_max;
          if (k_bw > 0) {
            // Adaptive bandwidth: the k-th nearest current inlier in X2 (at most r).
            cand.clear();
            for (int t = a.m_nb; t < a.m2; ++t)
              if (ids[t] >= 0 && ids[t] != i && p_prev[ids[t]] > 0.5) cand.push_back(d2[t]);
            if (static_cast<int>(cand.size()) >= k_bw) {
              std::nth_element(cand.begin(), cand.begin() + (k_bw - 1), cand.end());
              h2 = std::min(h2_max, std::max(cand[k_bw - 1], 1e-12 * a.r2));
            }
          }
          const ke::V3 x1i = a.x1[i], x2i = a.x2[i];
          for (int t = 0; t < a.m2; ++t) {
            const int j = ids[t];
            w[t] = 0;
            if (j < 0 || j == i) continue;  // leave-one-out
            const double wt = p_prev[j] * std::exp(-d2[t] / h2);
            if (wt > 0) w[t] = wt;
          }
          if (cs) {
            std::uint64_t seed = opt.seed ^ (0xD1B54A32D192ED03ull * (static_cast<std::uint64_t>(i) + 1));
            seed += 0x9E3779B97F4A7C15ull * static_cast<std::uint64_t>(it);
            LocalConsensus(a, i, ids, w.data(), h2, chi2_cons, opt.refine_consensus_quantile, chi2_q, projective,
                           opt.refine_consensus_samples, seed, p_prev.data(), *cs);
          }
          double W = 0;
          Eigen::Vector3d su = Eigen::Vector3d::Zero(), sv = Eigen::Vector3d::Zero();
          Eigen::Matrix3d suu = Eigen::Matrix3d::Zero(), svu = Eigen::Matrix3d::Zero();
          for (int t = 0; t < a.m2; ++t) {
            if (!(w[t] > 0)) continue;
            const int j = ids[t];
            const double wt = w[t];
            const ke::V3 du = ke::Sub(a.x2[j], x2i), dv = ke::Sub(a.x1[j], x1i);
            const Eigen::Vector3d u(du.x, du.y, du.z), v(dv.x, dv.y, dv.z);
            W += wt;
            su += wt * u;
            sv += wt * v;
            suu.noalias() += wt * u * u.transpose();
            svu.noalias() += wt * v * u.transpose();
          }
          if (!(W > 1e-300)) {  // no neighbour with weight: keep the EM residual
            e2[i] = a.e2_em[i];
            lev[i] = 0;
            continue;
          }
          const Eigen::Vector3d ub = su / W, vb = sv / W;
          Eigen::Matrix3d cuu = suu / W - ub * ub.transpose();
          Eigen::Matrix3d cvu = svu / W - vb * ub.transpose();
          // Ridge toward the EM similarity (degenerate or one-sided neighbourhoods).
          const double lam = opt.refine_ridge * h2 + 1e-12 * a.r2;
          cuu += lam * Eigen::Matrix3d::Identity();
          cvu += lam * A0[i];
          if (a.dims == 2) {  // z = 0 everywhere: the 2x2 block only
            cuu.row(2).setZero();
            cuu.col(2).setZero();
            cuu(2, 2) = 1;
            cvu.row(2).setZero();
            cvu.col(2).setZero();
          }
          const Eigen::Matrix3d ci = cuu.inverse();
          const Eigen::Matrix3d A = cvu * ci;
          const Eigen::Vector3d pred = vb - A * ub;  // the fit at u = 0 (x2_i), relative to x1_i
          e2[i] = pred.squaredNorm();
          // Variance factor of the prediction: sum_j l_j^2 with the local linear smoother's
          // equivalent kernel l_j = (w_j / W) (1 - ub^T C^-1 (u_j - ub)).
          const Eigen::Vector3d g = ci * ub;
          double sl = 0;
          for (int t = 0; t < a.m2; ++t) {
            if (!(w[t] > 0)) continue;
            const ke::V3 du = ke::Sub(a.x2[ids[t]], x2i);
            const double l = w[t] / W * (1 - g.dot(Eigen::Vector3d(du.x, du.y, du.z) - ub));
            sl += l * l;
          }
          lev[i] = sl;
          if (!std::isfinite(e2[i]) || !std::isfinite(lev[i])) {
            e2[i] = a.e2_em[i];
            lev[i] = 0;
          }
          if (projective) {
            double pe2 = 0, plev = 0;
            if (FitProjective2D(a, opt, i, ids, w.data(), h2, A0[i], &pe2, &plev)) {
              e2[i] = pe2;
              lev[i] = plev;
            }
          }
        }
      });
    });
    // M-step on the previous posterior (floored values carry no weight), then the E-step.
    double sp = 0, spe = 0;
    int good = 0;
    for (int i = 0; i < n; ++i) {
      const double wi = p_prev[i] > opt.p_floor ? p_prev[i] : 0.0;
      sp += wi;
      spe += wi * e2[i];
      if (p_prev[i] > 0.5 && e2[i] < a.H2) ++good;
    }
    sigma2 = std::max(spe / std::max(sp, 1e-300), 1e-12 * a.H2);
    if (opt.refine_robust_sigma) {
      // sigma^2 = D s_n^2 with s_n^2 the median of e^2 / (1 + lev) over the current inliers / the
      // chi^2_D median: matches far off the fit no longer widen the Gaussian, so they lose their
      // weight in the next fit (an M-estimator on the local model).
      std::vector<double> z;
      for (int i = 0; i < n; ++i)
        if (p_prev[i] > 0.5 && e2[i] < a.H2) z.push_back(e2[i] / (1 + lev[i]));
      if (z.size() >= 2) {
        std::nth_element(z.begin(), z.begin() + z.size() / 2, z.end());
        sigma2 = std::max(a.dims * z[z.size() / 2] / (a.dims == 2 ? 1.3862943611198906 : 2.3659738843753377),
                          1e-12 * a.H2);
      }
    }
    gamma = std::clamp(static_cast<double>(good) / n, opt.gamma_min, opt.gamma_max);
    const double c = backends::emdq::OutlierTerm(a.outlier_density * opt.refine_outlier_density_scale, sigma2, gamma,
                                                 a.dims, a.authors);
    double dp = 0;
    for (int i = 0; i < n; ++i) {
      p[i] = ke::Posterior(e2[i], sigma2, c, opt.p_floor);
      dp += std::abs(p[i] - p_prev[i]);
    }
    if (it >= 2 && dp / n < opt.stop_tolerance) break;
  }
  // Per-axis noise variance of the test. Robust: the median of e^2 / (1 + lev) over the refined
  // inliers divided by the chi^2_D median (1.386 in 2D, 2.366 in 3D), insensitive to mislocalised
  // matches a few noise levels off (which the loose uniform outlier term keeps at p > 0.5 and
  // which inflate the mixture's sigma^2). Otherwise the mixture's own sigma^2 / D.
  double s2 = sigma2 / a.dims;
  if (opt.refine_robust_noise) {
    std::vector<double> z;
    for (int i = 0; i < n; ++i)
      if (p[i] > 0.5 && e2[i] < a.H2 && (!opt.refine_require_em || a.p_em[i] > 0.5)) z.push_back(e2[i] / (1 + lev[i]));
    if (!z.empty()) {
      std::nth_element(z.begin(), z.begin() + z.size() / 2, z.end());
      s2 = std::max(z[z.size() / 2], 1e-12 * a.H2) / (a.dims == 2 ? 1.3862943611198906 : 2.3659738843753377);
    }
  }
  res->refined_noise_sigma2 = s2;
  res->refined_leverage = std::move(lev);
  res->refined_p = std::move(p);
  res->refined_error2 = std::move(e2);
  res->refined_sigma2 = sigma2;
  res->refine_iterations = std::min(it, opt.refine_iterations);
}

// Epipolar re-admission after the refined decision (EmdqOptions::refine_epipolar_confidence, 2D):
// for rigid non-planar scenes, where true matches with parallax sit far off any smooth 2D field.
// A fundamental matrix x1^T F x2 = 0 is fitted to the refined inliers (Hartley-normalised 8-point,
// rank 2, then 3 Cauchy-reweighted passes on the Sampson distance); a rejected match with
// e_refined^2 < Hd^2 is re-admitted when its squared Sampson distance is below chi2_1(c) s_F^2,
// s_F^2 = median Sampson^2 of the inliers / 0.455 (the chi2_1 median). Skipped (returns -1) when a
// single homography explains the inliers (robust fit: median transfer^2 <= refine_planar_factor x
// the refinement's noise variance x chi2_2 median): on a plane F is not determined. Returns the
// number of matches re-admitted.
int EpipolarReadmit(const EmdqOptions& opt, const std::vector<ke::V3>& x1, const std::vector<ke::V3>& x2, double Hd2,
                    EmdqResult* res) {
  const int n = static_cast<int>(x1.size());
  std::vector<int> S;
  for (int i = 0; i < n; ++i)
    if (res->inlier[i]) S.push_back(i);
  if (S.size() < 16) return 0;
  // Hartley normalisation of both point sets (over the inliers).
  auto norm_of = [&](const std::vector<ke::V3>& x) {
    double cx = 0, cy = 0;
    for (int i : S) {
      cx += x[i].x;
      cy += x[i].y;
    }
    cx /= S.size();
    cy /= S.size();
    double md = 0;
    for (int i : S) md += std::hypot(x[i].x - cx, x[i].y - cy);
    md /= S.size();
    const double sc = md > 0 ? std::sqrt(2.0) / md : 1.0;
    Eigen::Matrix3d T;
    T << sc, 0, -sc * cx, 0, sc, -sc * cy, 0, 0, 1;
    return T;
  };
  const Eigen::Matrix3d T1 = norm_of(x1), T2 = norm_of(x2);
  auto hom = [](const ke::V3& v) { return Eigen::Vector3d(v.x, v.y, 1.0); };
  double med_h2 = 0;
  // Planarity: the global homography x1 ~ G x2 on the inliers (normalised DLT, then 3 Cauchy-reweighted
  // passes on the transfer error, so that a few mismatches among the inliers do not decide).
  {
    std::vector<double> hw(n, 1.0);
    std::vector<double> t2;
    for (int pass = 0; pass < 4; ++pass) {
      Eigen::Matrix<double, 9, 9> M = Eigen::Matrix<double, 9, 9>::Zero();
      for (int i : S) {
        const Eigen::Vector3d a = T1 * hom(x1[i]), b = T2 * hom(x2[i]);
        Eigen::Matrix<double, 9, 1> r1, r2;
        r1 << 0, 0, 0, -b.x(), -b.y(), -1, a.y() * b.x(), a.y() * b.y(), a.y();
        r2 << b.x(), b.y(), 1, 0, 0, 0, -a.x() * b.x(), -a.x() * b.y(), -a.x();
        M.noalias() += hw[i] * (r1 * r1.transpose() + r2 * r2.transpose());
      }
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 9, 9>> es(M);
      const Eigen::Matrix<double, 9, 1> g = es.eigenvectors().col(0);
      Eigen::Matrix3d G;
      G << g(0), g(1), g(2), g(3), g(4), g(5), g(6), g(7), g(8);
      G = T1.inverse() * G * T2;
      t2.clear();
      std::vector<double> all(n, 1e300);
      for (int i : S) {
        const Eigen::Vector3d q = G * hom(x2[i]);
        all[i] = q.z() != 0 ? (q.head<2>() / q.z() - Eigen::Vector2d(x1[i].x, x1[i].y)).squaredNorm() : 1e300;
        t2.push_back(all[i]);
      }
      std::vector<double> tm = t2;
      std::nth_element(tm.begin(), tm.begin() + tm.size() / 2, tm.end());
      const double s2 = std::max(tm[tm.size() / 2], 1e-12);
      for (int i : S) hw[i] = 1.0 / (1.0 + all[i] / s2);
    }
    std::nth_element(t2.begin(), t2.begin() + t2.size() / 2, t2.end());
    med_h2 = t2[t2.size() / 2];
    if (med_h2 <= opt.refine_planar_factor * res->refined_noise_sigma2 * 1.3862943611198906) return -1;
  }
  // F by the normalised 8-point algorithm, then Cauchy IRLS on the Sampson distance.
  auto sampson2 = [&](const Eigen::Matrix3d& F, int i) {
    const Eigen::Vector3d a = hom(x1[i]), b = hom(x2[i]);
    const Eigen::Vector3d Fb = F * b, Fta = F.transpose() * a;
    const double e = a.dot(Fb), den = Fb.head<2>().squaredNorm() + Fta.head<2>().squaredNorm();
    return den > 0 ? e * e / den : 1e300;
  };
  std::vector<double> wgt(n, 1.0);
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();
  for (int pass = 0; pass < 4; ++pass) {
    Eigen::Matrix<double, 9, 9> M = Eigen::Matrix<double, 9, 9>::Zero();
    for (int i : S) {
      const Eigen::Vector3d a = T1 * hom(x1[i]), b = T2 * hom(x2[i]);
      Eigen::Matrix<double, 9, 1> r;
      r << a.x() * b.x(), a.x() * b.y(), a.x(), a.y() * b.x(), a.y() * b.y(), a.y(), b.x(), b.y(), 1;
      M.noalias() += wgt[i] * r * r.transpose();
    }
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 9, 9>> es(M);
    const Eigen::Matrix<double, 9, 1> f = es.eigenvectors().col(0);
    Eigen::Matrix3d Fn;
    Fn << f(0), f(1), f(2), f(3), f(4), f(5), f(6), f(7), f(8);
    Eigen::JacobiSVD<Eigen::Matrix3d> svd(Fn, Eigen::ComputeFullU | Eigen::ComputeFullV);
    Eigen::Vector3d sv = svd.singularValues();
    sv(2) = 0;
    Fn = svd.matrixU() * sv.asDiagonal() * svd.matrixV().transpose();
    F = T1.transpose() * Fn * T2;
    if (!F.allFinite()) return 0;
    std::vector<double> d2;
    for (int i : S) d2.push_back(sampson2(F, i));
    std::nth_element(d2.begin(), d2.begin() + d2.size() / 2, d2.end());
    const double s2 = std::max(d2[d2.size() / 2] / 0.4549364231195724, 1e-12);
    for (int i : S) wgt[i] = 1.0 / (1.0 + sampson2(F, i) / s2);
  }
  std::vector<double> d2;
  for (int i : S) d2.push_back(sampson2(F, i));
  std::nth_element(d2.begin(), d2.begin() + d2.size() / 2, d2.end());
  const double sF2 = std::max(d2[d2.size() / 2] / 0.4549364231195724, 1e-12);
  // chi2_1 quantile: x = (erf^-1(c))^2 * 2, by bisection on erf(sqrt(x / 2)).
  double lo = 0, hi = 100;
  for (int k = 0; k < 100; ++k) {
    const double m = 0.5 * (lo + hi);
    (std::erf(std::sqrt(m / 2)) < opt.refine_epipolar_confidence ? lo : hi) = m;
  }
  const double tau2 = 0.5 * (lo + hi) * sF2;
  int added = 0;
  for (int i = 0; i < n; ++i) {
    if (res->inlier[i] || !(res->refined_error2[i] < Hd2)) continue;
    if (sampson2(F, i) < tau2) {
      res->inlier[i] = 1;
      ++added;
    }
  }
  return added;
}

// NRSLAM_EMDQ_PROFILE=1: wall time of each stage of Run, printed to stderr per call.
bool EmdqProfileOn() {
  static const bool on = detail::EnvFlag("NRSLAM_EMDQ_PROFILE");
  return on;
}
struct EmdqProfile {
  using Clock = std::chrono::steady_clock;
  bool on = EmdqProfileOn();
  Clock::time_point t = Clock::now();
  double ms[5] = {0, 0, 0, 0, 0};  // setup, r1p, knn, em, finish
  double Lap() {
    const auto now = Clock::now();
    const double v = std::chrono::duration<double, std::milli>(now - t).count();
    t = now;
    return v;
  }
};
}  // namespace

Expected<EmdqResult> Emdq::Impl::Run(std::vector<ke::V3> p1, std::vector<ke::V3> p2, int d) {
  EmdqProfile prof;
  have_result = false;
  NRSLAM_RETURN_IF_ERROR(CheckInputs(p1, p2, opt.min_inliers, d));
  const int n = static_cast<int>(p1.size());
  dims = d;

  // ---- parameters ----
  double H, r_kernel, a_density;
  if (d == 2) {
    if (opt.scale > 0) {
      scale = opt.scale;
    } else if (opt.image_width > 0 && opt.image_height > 0) {
      scale = 0.5 * (opt.image_width / opt.scale_ref_width + opt.image_height / opt.scale_ref_height);
    } else {
      double lo[2] = {1e300, 1e300}, hi[2] = {-1e300, -1e300};
      for (const auto* v : {&p1, &p2})
        for (const auto& p : *v) {
          lo[0] = std::min(lo[0], p.x);
          hi[0] = std::max(hi[0], p.x);
          lo[1] = std::min(lo[1], p.y);
          hi[1] = std::max(hi[1], p.y);
        }
      scale = 0.5 * ((hi[0] - lo[0]) / opt.scale_ref_width + (hi[1] - lo[1]) / opt.scale_ref_height);
    }
    H = opt.threshold_px * scale;
    r_kernel = opt.kernel_radius_px * scale;
    a_density = opt.outlier_density_px / (scale * scale);
    beta2 = opt.field_beta_px / (scale * scale);
    unc_mult = 1.0;
    unc_len2 = scale * scale;
  } else {
    if (opt.scale_3d > 0) {
      scale = opt.scale_3d;
    } else {
      double s = 0;
      for (const auto* v : {&p1, &p2}) {
        ke::V3 c{0, 0, 0};
        for (const auto& p : *v) {
          c.x += p.x;
          c.y += p.y;
          c.z += p.z;
        }
        c.x /= n;
        c.y /= n;
        c.z /= n;
        double acc = 0;
        for (const auto& p : *v) acc += ke::Norm2(ke::Sub(p, c));
        s += 0.5 * std::sqrt(acc / n);
      }
      scale = s;
    }
    H = opt.threshold_rel_3d * scale;
    r_kernel = opt.kernel_radius_rel_3d * scale;
    a_density = opt.outlier_density_rel_3d / (scale * scale * scale);
    beta2 = opt.field_beta_rel_3d / (r_kernel * r_kernel);
    const double unit = H / opt.threshold_px;  // "scale" of the 3D frame in threshold units
    unc_mult = unit * unit;
    unc_len2 = unit * unit;
  }
  if (!(H > 0) || !std::isfinite(H))
    return InvalidArgument("Emdq: the inlier threshold H = " + std::to_string(H) +
                           " is not positive (scale from degenerate points?)");
  const double H2 = H * H;
  // Final decision threshold (0 = H).
  const double Hd_opt = d == 2 ? opt.decision_threshold_px * scale : opt.decision_threshold_rel_3d * scale;
  const double Hd2 = Hd_opt > 0 ? Hd_opt * Hd_opt : H2;
  const double beta = 1.0 / (r_kernel * r_kernel);
  // Local R1P support window (0 = all matches).
  const double rho = d == 2 ? opt.r1p_support_radius_px * scale : opt.r1p_support_radius_rel_3d * scale;
  const double rho2 = rho > 0 ? rho * rho : 0.0;

  EmdqResult res;
  res.dims = d;
  res.scale = scale;
  res.threshold = H;
  res.kernel_radius = r_kernel;
  res.outlier_density = a_density;
  res.backend = ctx.backend();

  // ---- Stage A: R1P-RANSAC ----
  std::vector<std::uint8_t> mask(n, 0);
  std::vector<double> best_d(n, kBigDistance), consensus(n, 1.0), mu_v(n, 1.0);
  std::vector<ke::Dq> dq_v(n);
  std::vector<std::int32_t> order(n);
  for (int i = 0; i < n; ++i) order[i] = i;
  {
    std::mt19937_64 rng(opt.seed);
    for (int i = n; i > 1; --i) std::swap(order[i - 1], order[static_cast<int>(rng() % static_cast<std::uint64_t>(i))]);
  }
  const int trials = std::min(opt.max_r1p_trials, n);
  double stop_t = std::numeric_limits<double>::infinity();
  double ratio = 0;
  int scored = 0, rejected_scale = 0, rejected_count = 0;
  std::vector<ke::V3> s1(n), s2(n);
  std::vector<double> dist(n), n1(n), n2(n);
  std::vector<std::uint8_t> local(rho2 > 0 ? n : 0);
  const double kappa = opt.r1p_distance_tolerance;
  const double log_fail = std::log(1.0 - opt.r1p_confidence);
  // On CUDA the trials are scored on the device in chunks, in order (64 first, then doubling: the
  // replay reached trial indices 32-64 at N = 500 in the benchmark, masked trials included, and
  // each chunk is one round trip); the accept/stop logic below replays them in order, exactly as
  // the CPU path that scores each trial on demand.
  std::vector<double> g_R, g_mu, g_score, g_dist;
  std::vector<int> g_count, g_local;
  int on_device = 0;  // trials [0, on_device) are scored in g_*
  auto score_on_device = [&](int upto) -> Status {
#if NRSLAM_WITH_CUDA
    if (g_mu.empty()) {
      g_R.resize(static_cast<std::size_t>(trials) * 9);
      g_mu.resize(trials);
      g_score.resize(trials);
      g_count.resize(trials);
      g_local.resize(trials);
      g_dist.resize(static_cast<std::size_t>(trials) * n);
    }
    const int first = on_device;
    const int last = std::min(trials, std::max(upto, first + std::max(64, first)));
    backends::emdq::R1pArgs ra;
    ra.n = n;
    ra.dims = d;
    ra.num_trials = last - first;
    ra.irls_iterations = opt.irls_iterations;
    ra.x1 = p1.data();
    ra.x2 = p2.data();
    ra.anchors = order.data() + first;
    ra.H = H;
    ra.support_radius2 = rho2;
    ra.kappa = opt.r1p_distance_tolerance;
    ra.out_local = g_local.data() + first;
    ra.out_R = g_R.data() + static_cast<std::size_t>(first) * 9;
    ra.out_mu = g_mu.data() + first;
    ra.out_count = g_count.data() + first;
    ra.out_score = g_score.data() + first;
    ra.out_dist = g_dist.data() + static_cast<std::size_t>(first) * n;
    NRSLAM_RETURN_IF_ERROR(backends::emdq::cuda::ScoreR1pTrials(ctx, ra));
    on_device = last;
#else
    (void)upto;
#endif
    return Status::Ok();
  };
  const bool device_trials = ctx.is_cuda();
  // Stages A-C in one device sequence (CUDA with the device graph): see RunR1pEm.
  const int m_nb = std::min(opt.neighbours, n - 1) + 1;  // + self slot
  const int m2 = 2 * m_nb;
  const bool leave_one_out = opt.leave_one_out, weight_by_mask = opt.weight_by_r1p_mask;
  const bool device_graph = ctx.is_cuda() && opt.refine_iterations == 0;
  std::vector<double> p(n), e2(n, 0.0);
  backends::emdq::EmStats st;
  bool fused = false;
#if NRSLAM_WITH_CUDA
  fused = device_graph && backends::emdq::cuda::R1pEmFusedWanted();
#endif
  if (prof.on) prof.ms[0] = prof.Lap();
  // The EM stage's arguments (both paths; the host-replay path adds the graph, sigma^2 and gamma).
  const bool authors = opt.normaliser == EmdqNormaliser::kAuthorsCpp;
  backends::emdq::EmArgs ea;
  ea.n = n;
  ea.m2 = m2;
  ea.dims = d;
  ea.x1 = p1.data();
  ea.x2 = p2.data();
  ea.m_nb = m_nb;
  ea.beta = beta;
  ea.leave_one_out = leave_one_out;
  ea.weight_by_mask = weight_by_mask;
  ea.r1p_mask = mask.data();
  ea.p = p.data();
  ea.dq = dq_v.data();
  ea.mu = mu_v.data();
  ea.e2 = e2.data();
  ea.H2 = H2;
  ea.outlier_density = a_density;
  ea.sigma2 = H2;
  ea.gamma_min = opt.gamma_min;
  ea.gamma_max = opt.gamma_max;
  ea.p_floor = opt.p_floor;
  ea.stop_tolerance = opt.stop_tolerance;
  ea.max_iterations = opt.max_iterations;
  ea.authors_normaliser = authors;
  ea.align_signs = opt.align_signs;
#if NRSLAM_WITH_CUDA
  if (fused) {
    backends::emdq::R1pEmArgs fa;
    fa.num_trials = trials;
    fa.anchors = order.data();
    fa.irls_iterations = opt.irls_iterations;
    fa.H = H;
    fa.kappa = opt.r1p_distance_tolerance;
    fa.support_radius2 = rho2;
    fa.min_inliers = opt.min_inliers;
    fa.min_local_inliers = opt.r1p_min_local_inliers;
    fa.check_scale = opt.check_scale;
    fa.min_scale = opt.min_scale;
    fa.max_scale = opt.max_scale;
    fa.log_fail = log_fail;
    fa.min_r1p_ratio = opt.min_r1p_ratio;
    fa.mask = mask.data();
    fa.em = ea;
    fa.profile = prof.on;
    backends::emdq::R1pSummary rs;
    NRSLAM_RETURN_IF_ERROR(backends::emdq::cuda::RunR1pEm(ctx, fa, &rs, &st));
    scored = rs.scored;
    rejected_scale = rs.rejected_scale;
    rejected_count = rs.rejected_count;
    ratio = rs.ratio;
    on_device = trials;
  }
#endif
  for (int k = 0; k < trials && !fused; ++k) {
    const int b = order[k];
    if (mask[b]) continue;
    if (stop_t < k) break;
    ++scored;
    double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    double m = 1;
    int count = 0, n_local = n;
    double score = 0;
    bool score_pending = false, fit_pending = false;
    const double* dk = dist.data();
    if (device_trials && k >= on_device) NRSLAM_RETURN_IF_ERROR(score_on_device(k + 1));
    if (device_trials) {
      std::copy(g_R.begin() + 9 * k, g_R.begin() + 9 * k + 9, R);
      m = g_mu[k];
      count = g_count[k];
      score = g_score[k];
      n_local = g_local[k];
      dk = g_dist.data() + static_cast<std::size_t>(k) * n;
    } else {
      for (int j = 0; j < n; ++j) {
        s1[j] = ke::Sub(p1[j], p1[b]);
        s2[j] = ke::Sub(p2[j], p2[b]);
        n1[j] = ke::Norm2(s1[j]);
        n2[j] = ke::Norm2(s2[j]);
      }
      if (rho2 > 0) {
        n_local = 0;
        for (int j = 0; j < n; ++j) {
          local[j] = n2[j] < rho2;
          n_local += local[j];
        }
      }
      for (int it = 0; it < opt.irls_iterations; ++it) {
        const bool general = rho2 > 0 || kappa > 0;
        if (general && d == 2)
          IrlsPass<2, true>(n, s1.data(), s2.data(), n1.data(), n2.data(), local.data(), rho2, kappa, H, m, R, dist.data());
        else if (general)
          IrlsPass<3, true>(n, s1.data(), s2.data(), n1.data(), n2.data(), local.data(), rho2, kappa, H, m, R, dist.data());
#if defined(__SSE2__)
        else if (it + 1 == opt.irls_iterations) {  // last pass: R refitted only if the trial is kept
          fit_pending = true;
          if (d == 2)
            IrlsPassPacked<2, false>(n, s1.data(), s2.data(), n1.data(), n2.data(), H, m, R, dist.data());
          else
            IrlsPassPacked<3, false>(n, s1.data(), s2.data(), n1.data(), n2.data(), H, m, R, dist.data());
        } else if (d == 2)
          IrlsPassPacked<2>(n, s1.data(), s2.data(), n1.data(), n2.data(), H, m, R, dist.data());
        else
          IrlsPassPacked<3>(n, s1.data(), s2.data(), n1.data(), n2.data(), H, m, R, dist.data());
#else
        else if (d == 2)
          IrlsPass<2, false>(n, s1.data(), s2.data(), n1.data(), n2.data(), nullptr, 0, 0, H, m, R, dist.data());
        else
          IrlsPass<3, false>(n, s1.data(), s2.data(), n1.data(), n2.data(), nullptr, 0, 0, H, m, R, dist.data());
#endif
      }
      for (int j = 0; j < n; ++j) count += dist[j] < H;
      score_pending = true;  // the soft consensus is needed only by a trial that passes the checks below
    }
    // Support needed: n_min scaled to the window's share of the matches, at least r1p_min_local_inliers
    // (equal to n_min when the window holds every match).
    const int n_req =
        rho2 > 0 ? std::min(opt.min_inliers,
                            std::max(opt.r1p_min_local_inliers,
                                     static_cast<int>(std::ceil(double(opt.min_inliers) * n_local / n - 1e-9))))
                 : opt.min_inliers;
    if (opt.check_scale && (m < opt.min_scale || m > opt.max_scale)) {
      ++rejected_scale;
      continue;
    }
    if (!std::isfinite(m) || m <= 0) {
      ++rejected_scale;
      continue;
    }
    if (count < n_req) {
      ++rejected_count;
      continue;
    }
    if (fit_pending) {
      if (d == 2)
        FitFromDistances<2>(n, s1.data(), s2.data(), dist.data(), H, R);
      else
        FitFromDistances<3>(n, s1.data(), s2.data(), dist.data(), H, R);
    }
    if (score_pending) {
      for (int j = 0; j < n; ++j) score += std::exp(-dist[j] * dist[j] / (2 * H2));
    }
    double q[4];
    ke::QuatFromRotation(R, q);
    const ke::V3 rx = Rot(R, p2[b]);
    const ke::V3 t{p1[b].x / m - rx.x, p1[b].y / m - rx.y, p1[b].z / m - rx.z};
    const ke::Dq trial = ke::DqFromRt(q, t);
    for (int j = 0; j < n; ++j) {
      if (dk[j] < H && dk[j] < best_d[j]) {
        dq_v[j] = trial;
        mu_v[j] = m;
        best_d[j] = dk[j];
        mask[j] = 1;
        consensus[j] = score;
      }
    }
    int nm = 0;
    for (int j = 0; j < n; ++j) nm += mask[j];
    ratio = static_cast<double>(nm) / n;
    const double qf = std::max(0.01, 1.0 - opt.min_inliers / ((1.0 - ratio) * n + 1e-8));
    stop_t = log_fail / std::log(qf);
  }
  if (prof.on) prof.ms[1] = prof.Lap();
  res.r1p_trials = scored;
  res.r1p_ratio = ratio;
  res.r1p_inlier = mask;
  res.num_r1p_inliers = 0;
  for (auto v : mask) res.num_r1p_inliers += v;
  if (ratio < opt.min_r1p_ratio || res.num_r1p_inliers == 0) {
    std::ostringstream os;
    os << "Emdq: R1P-RANSAC inlier ratio " << ratio << " is below EmdqOptions.min_r1p_ratio = " << opt.min_r1p_ratio
       << " after " << scored << " trial(s) on " << n << " matches (" << rejected_scale
       << " rejected by the scale check [" << opt.min_scale << ", " << opt.max_scale << "], " << rejected_count
       << " with fewer than " << opt.min_inliers << " inliers within H = " << H
       << "): no consistent motion (all outliers?)";
    return Status(StatusCode::kNotConverged, os.str());
  }

  // ---- Stage B: neighbour graph ----
  // On CUDA the graph is built on the device next to the EM loop (the same neighbour sets), unless
  // the host's local affine refinement needs it.
  std::vector<std::int32_t> nb_ids(device_graph ? 0 : static_cast<std::size_t>(n) * m2, -1);
  std::vector<double> nb_w(device_graph ? 0 : static_cast<std::size_t>(n) * m2, 0.0);
  // Squared neighbour distances (in the slot's space), kept for the local affine refinement.
  std::vector<double> nb_d2(opt.refine_iterations > 0 ? static_cast<std::size_t>(n) * m2 : 0, 0.0);
  // All-points kNN on uniform bucket grids (same neighbour sets as the kd-tree's, fewer operations).
  if (!device_graph) {  // host graph
    emdq_detail::GridKnn grid1, grid2;
    grid1.Build(p1.data(), n, d, m_nb);
    grid2.Build(p2.data(), n, d, m_nb);
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, n, 64), [&](const tbb::blocked_range<int>& rg) {
        std::vector<std::int32_t> ids(m_nb);
        std::vector<double> dd(m_nb);
        std::vector<std::uint64_t> keys;
        std::vector<double> ex(m_nb);
        for (int i = rg.begin(); i < rg.end(); ++i) {
          for (int space = 0; space < 2; ++space) {
            const auto& grid = space == 0 ? grid1 : grid2;
            const int c = grid.KnnUnordered(space == 0 ? p1[i] : p2[i], m_nb, ids.data(), dd.data(), keys);
            // exp(-beta d^2) of the whole list at once (emdq_detail::ExpNonPositive, < 1 ulp).
            for (int t = 0; t < c; ++t) ex[t] = -beta * dd[t];
            emdq_detail::ExpNonPositive(ex.data(), ex.data(), c);
            for (int t = 0; t < c; ++t) {
              const std::size_t slot = static_cast<std::size_t>(i) * m2 + space * m_nb + t;
              const int j = ids[t];
              double w = 0.0;  // self, leave-one-out
              if (j != i || !leave_one_out) {
                w = ex[t] + 1e-8;
                if (weight_by_mask) w *= mask[j] + 0.1;
              }
              nb_ids[slot] = j;
              nb_w[slot] = w;
              if (!nb_d2.empty()) nb_d2[slot] = dd[t];
            }
          }
        }
      });
    });
  }

  if (prof.on) prof.ms[2] = prof.Lap();
  // ---- Stage C: EM ----
  const double D = d;
  double sigma2 = H2;
  double gamma = std::clamp(ratio, opt.gamma_min, opt.gamma_max);
  // Initial posterior: the authors' C++ uses a * sigma^2 here (a factor-2 pi inconsistency).
  auto outlier_term = [&](double s2, double g, bool /*init*/) {
    const double norm = authors ? s2 : std::pow(2 * M_PI * s2, D / 2);
    return a_density * norm * (1 - g) / g;
  };
  if (!fused) {
    const double c = outlier_term(sigma2, gamma, true);
    for (int i = 0; i < n; ++i) {
      const double g0 = std::exp(-best_d[i] * best_d[i] / (2 * sigma2));
      p[i] = std::max(opt.p_floor, g0 / (g0 + c) * consensus[i]);
    }
  }
  ea.nb_ids = device_graph ? nullptr : nb_ids.data();
  ea.nb_w = device_graph ? nullptr : nb_w.data();
  ea.sigma2 = sigma2;
  ea.gamma = gamma;
  if (fused) {
    // RunR1pEm ran the EM already.
  }
#if NRSLAM_WITH_CUDA
  else if (ctx.is_cuda())
    NRSLAM_RETURN_IF_ERROR(backends::emdq::cuda::RunEm(ctx, ea, &st));
#endif
  else
    NRSLAM_RETURN_IF_ERROR(backends::emdq::cpu::RunEm(ctx, ea, &st));
  if (prof.on) prof.ms[3] = prof.Lap();
  const int iter = st.iterations;
  const bool converged = st.converged;
  sigma2 = st.sigma2;
  gamma = st.gamma;
  res.iterations = iter;
  res.converged = converged;
  res.sigma2 = sigma2;
  res.gamma = gamma;
  res.inlier.assign(n, 0);
  res.p = p;
  res.error2 = e2;
  res.error2_normalised.resize(n);
  res.dq.resize(n);
  res.mu = mu_v;
  if (opt.refine_iterations > 0) {
    RefineArgs ra;
    ra.n = n;
    ra.m2 = m2;
    ra.m_nb = m_nb;
    ra.dims = d;
    ra.x1 = p1.data();
    ra.x2 = p2.data();
    ra.nb_ids = nb_ids.data();
    ra.nb_d2 = nb_d2.data();
    ra.p_em = p.data();
    ra.e2_em = e2.data();
    ra.dq = dq_v.data();
    ra.mu = mu_v.data();
    ra.H2 = H2;
    ra.r2 = r_kernel * r_kernel;
    ra.outlier_density = a_density;
    ra.sigma2 = sigma2;
    ra.gamma = gamma;
    ra.authors = authors;
    RefineAffine(ctx, opt, ra, &res);
  }
  const double chi2 = opt.refine_confidence > 0 ? ChiSquareQuantile(d, opt.refine_confidence) : 0.0;
  for (int i = 0; i < n; ++i) {
    if (opt.refine_iterations > 0) {
      const double re2 = res.refined_error2[i];
      res.inlier[i] = res.refined_p[i] > 0.5 && re2 < Hd2 && (!opt.refine_require_em || p[i] > 0.5) &&
                      (chi2 <= 0 || re2 < chi2 * res.refined_noise_sigma2 * (1 + res.refined_leverage[i]));
    } else
      res.inlier[i] = p[i] > 0.5 && e2[i] < Hd2;
    res.num_inliers += res.inlier[i];
    res.error2_normalised[i] = e2[i] / H2;
    std::copy(dq_v[i].v, dq_v[i].v + 8, res.dq[i].begin());
  }

  if (d == 2 && opt.refine_iterations > 0 && opt.refine_epipolar_confidence > 0) {
    const int added = EpipolarReadmit(opt, p1, p2, Hd2, &res);
    res.epipolar_readmitted = added;
    if (added > 0) res.num_inliers += added;
  }

  // Keep the field.
  x2 = std::move(p2);
  dq = std::move(dq_v);
  mu = std::move(mu_v);
  err2 = e2;
  inlier_ids.clear();
  x2_inliers.clear();
  for (int i = 0; i < n; ++i)
    if (res.inlier[i]) {
      inlier_ids.push_back(i);
      x2_inliers.push_back(x2[i]);
    }
  trees_ready = false;  // rebuilt by the next CPU field query
  if (prof.on) {
    prof.ms[4] = prof.Lap();
    std::fprintf(stderr,
                 "emdq profile (%s, %dD, n=%d): setup %.3f, r1p %.3f (%d trials scored, %d on the device), knn %.3f, "
                 "em %.3f (%d iterations), finish %.3f ms\n",
                 ctx.is_cuda() ? (fused ? "cuda fused: r1p = r1p + graph + em" : "cuda") : "cpu", d, n, prof.ms[0],
                 prof.ms[1], scored, on_device, prof.ms[2],
                 prof.ms[3], iter, prof.ms[4]);
  }
  if (res.num_inliers < opt.min_inliers)
    return Status(StatusCode::kNotConverged, "Emdq: the EM loop kept " + std::to_string(res.num_inliers) +
                                                 " inlier(s) out of " + std::to_string(n) +
                                                 " matches, fewer than EmdqOptions.min_inliers = " +
                                                 std::to_string(opt.min_inliers) + " (no consistent motion)");
  have_result = true;
  return res;
}

Emdq::Emdq() : impl_(std::make_unique<Impl>()) {}
Emdq::~Emdq() = default;
Emdq::Emdq(Emdq&&) noexcept = default;
Emdq& Emdq::operator=(Emdq&&) noexcept = default;

Expected<Emdq> Emdq::Create(const Context& ctx, const EmdqOptions& options) {
  if (!ctx.valid()) return InvalidArgument("Emdq::Create: empty Context");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  Emdq e;
  e.impl_->ctx = ctx;
  e.impl_->opt = options;
  return e;
}

const EmdqOptions& Emdq::options() const { return impl_->opt; }
const Context& Emdq::context() const { return impl_->ctx; }

Expected<EmdqResult> Emdq::Compute2D(std::span<const Eigen::Vector2d> x1, std::span<const Eigen::Vector2d> x2) {
  std::vector<ke::V3> a(x1.size()), b(x2.size());
  for (std::size_t i = 0; i < x1.size(); ++i) a[i] = {x1[i].x(), x1[i].y(), 0.0};
  for (std::size_t i = 0; i < x2.size(); ++i) b[i] = {x2[i].x(), x2[i].y(), 0.0};
  return impl_->Run(std::move(a), std::move(b), 2);
}

Expected<EmdqResult> Emdq::Compute3D(std::span<const Eigen::Vector3d> x1, std::span<const Eigen::Vector3d> x2) {
  std::vector<ke::V3> a(x1.size()), b(x2.size());
  for (std::size_t i = 0; i < x1.size(); ++i) a[i] = {x1[i].x(), x1[i].y(), x1[i].z()};
  for (std::size_t i = 0; i < x2.size(); ++i) b[i] = {x2[i].x(), x2[i].y(), x2[i].z()};
  return impl_->Run(std::move(a), std::move(b), 3);
}

Expected<std::vector<EmdqFieldSample>> Emdq::EvaluateField(std::span<const Eigen::Vector3d> x) const {
  const Impl& im = *impl_;
  if (!im.have_result) return FailedPrecondition("Emdq::EvaluateField: no successful Compute2D/Compute3D yet");
  for (std::size_t i = 0; i < x.size(); ++i)
    if (!x[i].allFinite())
      return InvalidArgument("Emdq::EvaluateField: query " + std::to_string(i) + " has non-finite coordinates");
  std::vector<EmdqFieldSample> out(x.size());
  const int kf = std::min<int>(im.opt.field_neighbours, static_cast<int>(im.x2_inliers.size()));
  const int ku = std::min<int>(im.opt.uncertainty_neighbours, static_cast<int>(im.x2.size()));
  const bool align = im.opt.align_signs;
  std::vector<ke::V3> qs(x.size());
  for (std::size_t i = 0; i < x.size(); ++i) qs[i] = {x[i].x(), x[i].y(), im.dims == 3 ? x[i].z() : 0.0};
  std::vector<ke::V3> ox(x.size());
  std::vector<ke::Dq> odq(x.size());
  std::vector<double> omu(x.size()), ounc(x.size());
#if NRSLAM_WITH_CUDA
  if (im.ctx.is_cuda()) {
    backends::emdq::FieldArgs fa;
    fa.num_queries = x.size();
    fa.queries = qs.data();
    fa.num_inliers = static_cast<int>(im.x2_inliers.size());
    fa.x2_inliers = im.x2_inliers.data();
    fa.inlier_ids = im.inlier_ids.data();
    fa.n = static_cast<int>(im.x2.size());
    fa.x2 = im.x2.data();
    fa.dq = im.dq.data();
    fa.mu = im.mu.data();
    fa.e2 = im.err2.data();
    fa.dims = im.dims;
    fa.k_field = std::min(kf, backends::emdq::kMaxFieldK);
    fa.k_unc = std::min(ku, backends::emdq::kMaxFieldK);
    fa.beta2 = im.beta2;
    fa.unc_mult = im.unc_mult;
    fa.unc_len2 = im.unc_len2;
    fa.align_signs = align;
    fa.out_x = ox.data();
    fa.out_dq = odq.data();
    fa.out_mu = omu.data();
    fa.out_unc = ounc.data();
    fa.profile = EmdqProfileOn();
    const auto t0 = std::chrono::steady_clock::now();
    NRSLAM_RETURN_IF_ERROR(backends::emdq::cuda::EvaluateField(im.ctx, fa));
    if (EmdqProfileOn())
      std::fprintf(stderr, "emdq field (cuda): %zu queries, %d inliers, %.3f ms\n", x.size(), fa.num_inliers,
                   std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  } else
#endif
  {
    im.EnsureTrees();
    im.ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<std::size_t>(0, x.size(), 256), [&](const auto& rg) {
        std::vector<std::int32_t> ids(std::max(kf, ku));
        std::vector<double> dd(std::max(kf, ku));
        emdq_detail::KdTree::Heap heap;
        for (std::size_t q = rg.begin(); q < rg.end(); ++q) {
          const int c = im.tree_inl.Knn(qs[q], kf, ids.data(), dd.data(), heap);
          ke::FieldBlend(qs[q], ids.data(), dd.data(), c, im.inlier_ids.data(), im.dq.data(), im.mu.data(), im.beta2,
                         align, &ox[q], &odq[q], &omu[q]);
          const int cu = im.tree_all.Knn(qs[q], ku, ids.data(), dd.data(), heap);
          ounc[q] = ke::FieldUncertainty(ids.data(), dd.data(), cu, im.err2.data(), im.unc_mult, im.unc_len2);
        }
      });
    });
  }
  for (std::size_t q = 0; q < x.size(); ++q) {
    EmdqFieldSample& o = out[q];
    o.x_mapped = Eigen::Vector3d(ox[q].x, ox[q].y, ox[q].z);
    std::copy(odq[q].v, odq[q].v + 8, o.dq.begin());
    o.mu = omu[q];
    o.uncertainty = ounc[q];
  }
  return out;
}

Expected<std::vector<EmdqFieldSample>> Emdq::EvaluateField2D(std::span<const Eigen::Vector2d> x) const {
  std::vector<Eigen::Vector3d> q(x.size());
  for (std::size_t i = 0; i < x.size(); ++i) q[i] = Eigen::Vector3d(x[i].x(), x[i].y(), 0.0);
  return EvaluateField(q);
}

}  // namespace nrslam
