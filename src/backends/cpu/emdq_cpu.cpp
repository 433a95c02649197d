// CPU (TBB) backend of the EMDQ EM loop: per-match blending, residual and posterior in parallel,
// deterministic serial reductions.
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "backends/emdq_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::emdq {
namespace ke = kernels::emdq;

namespace {
// BlendLanes inlined into one function (GCC then keeps the lanes' sums in registers, packed).
#if defined(__GNUC__)
__attribute__((flatten))
#endif
void BlendPair(const std::int32_t* const* ids, const double* const* kw, int m2, const double* p, const Dq* dq,
               const double* mu, bool align, Dq* const* od, double* const* om, const std::uint8_t* cone) {
  ke::BlendLanes<2>(ids, kw, m2, p, dq, mu, align, od, om, cone);
}
#if defined(__GNUC__)
__attribute__((flatten))
#endif
void BlendSingle(const std::int32_t* const* ids, const double* const* kw, int m2, const double* p, const Dq* dq,
                 const double* mu, bool align, Dq* const* od, double* const* om, const std::uint8_t* cone) {
  ke::BlendLanes<1>(ids, kw, m2, p, dq, mu, align, od, om, cone);
}
}  // namespace

Status cpu::RunEm(const Context& ctx, const EmArgs& a, EmStats* stats) {
  if (a.nb_ids == nullptr || a.nb_w == nullptr)
    return InternalError("emdq cpu::RunEm: the CPU backend needs the host neighbour graph");
  const int n = a.n;
  std::vector<double> p_prev(n);
  std::vector<Dq> dq_new(n);
  std::vector<double> mu_new(n);
  std::vector<Dq> dq_cur(a.dq, a.dq + n);
  std::vector<double> mu_cur(a.mu, a.mu + n);
  std::vector<std::uint8_t> cone(n, 0);
  double sigma2 = a.sigma2, gamma = a.gamma;
  int iter = 0;
  bool converged = false;
  for (iter = 1; iter <= a.max_iterations; ++iter) {
    std::copy(a.p, a.p + n, p_prev.begin());
    const double c = OutlierTerm(a.outlier_density, sigma2, gamma, a.dims, a.authors_normaliser);
    const double s2_now = sigma2;
    // Which current quaternions lie in the identity cone (lets BlendLanes skip the sign tests).
    if (a.align_signs)
      for (int j = 0; j < n; ++j) cone[j] = ke::InIdentityCone(dq_cur[j]);
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, n, 128), [&](const tbb::blocked_range<int>& rg) {
        for (int i = rg.begin(); i < rg.end(); ++i) {
          // Blends two matches at a time (independent dependency chains, same arithmetic per match).
          if ((i - rg.begin()) % 2 == 0) {
            const std::size_t off = static_cast<std::size_t>(i) * a.m2;
            if (i + 1 < rg.end()) {
              const std::int32_t* ids[2] = {a.nb_ids + off, a.nb_ids + off + a.m2};
              const double* kw[2] = {a.nb_w + off, a.nb_w + off + a.m2};
              Dq* od[2] = {&dq_new[i], &dq_new[i + 1]};
              double* om[2] = {&mu_new[i], &mu_new[i + 1]};
              BlendPair(ids, kw, a.m2, p_prev.data(), dq_cur.data(), mu_cur.data(), a.align_signs, od, om, cone.data());
            } else {
              const std::int32_t* ids = a.nb_ids + off;
              const double* kw = a.nb_w + off;
              Dq* od = &dq_new[i];
              double* om = &mu_new[i];
              BlendSingle(&ids, &kw, a.m2, p_prev.data(), dq_cur.data(), mu_cur.data(), a.align_signs, &od, &om,
                          cone.data());
            }
          }
          const ke::V3 w = ke::Warp(dq_new[i], a.x2[i]);
          const ke::V3 e{a.x1[i].x - mu_new[i] * w.x, a.x1[i].y - mu_new[i] * w.y, a.x1[i].z - mu_new[i] * w.z};
          a.e2[i] = ke::Norm2(e);
          a.p[i] = ke::Posterior(a.e2[i], s2_now, c, a.p_floor);
          // Re-anchoring: mu_i W(sigma_i, x2_i) = x1_i exactly.
          ke::Reanchor(dq_new[i], {e.x / mu_new[i], e.y / mu_new[i], e.z / mu_new[i]});
        }
      });
    });
    double sp = 0, spe = 0, dp = 0;
    int good = 0;
    for (int i = 0; i < n; ++i) {
      sp += a.p[i];
      spe += a.p[i] * a.e2[i];
      dp += std::abs(a.p[i] - p_prev[i]);
      if (a.p[i] > 0.5 && a.e2[i] < a.H2) ++good;
    }
    sigma2 = std::max(spe / std::max(sp, 1e-300), 1e-12 * a.H2);
    gamma = std::clamp(static_cast<double>(good) / n, a.gamma_min, a.gamma_max);
    dq_cur.swap(dq_new);
    mu_cur.swap(mu_new);
    if (iter >= 2 && dp / n < a.stop_tolerance) {
      converged = true;
      break;
    }
  }
  std::copy(dq_cur.begin(), dq_cur.end(), a.dq);
  std::copy(mu_cur.begin(), mu_cur.end(), a.mu);
  stats->iterations = std::min(iter, a.max_iterations);
  stats->converged = converged;
  stats->sigma2 = sigma2;
  stats->gamma = gamma;
  return Status::Ok();
}

}  // namespace nrslam::backends::emdq
