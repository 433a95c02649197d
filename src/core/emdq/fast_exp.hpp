// Internal (host only): exp(x) for x <= 0, two values per SSE2 register, for the EMDQ neighbour-graph
// weights exp(-beta d^2). The classic fdlibm reduction x = k ln2 + r (ln2 split in a high part with
// trailing zeros, so k * ln2_hi is exact) and its rational approximation of exp(r) on |r| <= ln2 / 2,
// error < 1 ulp (glibc's std::exp differs from it by at most an ulp). Every value takes the same
// path whatever its position (the scalar tail runs the same formula), so results are deterministic.
// x < -708 (results below the normal range) and NaN fall back to std::exp.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace nrslam::emdq_detail {

namespace fast_exp {
inline constexpr double kInvLn2 = 1.44269504088896338700e+00;
inline constexpr double kLn2Hi = 6.93147180369123816490e-01;
inline constexpr double kLn2Lo = 1.90821492927058770002e-10;
inline constexpr double kP1 = 1.66666666666666019037e-01;
inline constexpr double kP2 = -2.77777777770155933842e-03;
inline constexpr double kP3 = 6.61375632143793436117e-05;
inline constexpr double kP4 = -1.65339022054652515390e-06;
inline constexpr double kP5 = 4.13813679705723846039e-08;
inline constexpr double kMin = -708.0;  // 2^k stays normal (k >= -1022)
}  // namespace fast_exp

// One value, the same arithmetic as the packed lanes.
inline double ExpNonPositive(double x) {
  using namespace fast_exp;
  if (!(x >= kMin) || x > 0) return std::exp(x);
  const double kd = std::nearbyint(x * kInvLn2);  // round to nearest, as cvtpd2dq
  const double hi = x - kd * kLn2Hi, lo = kd * kLn2Lo;
  const double r = hi - lo;
  const double t = r * r;
  const double c = r - t * (kP1 + t * (kP2 + t * (kP3 + t * (kP4 + t * kP5))));
  const double y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
  const std::uint64_t bits = static_cast<std::uint64_t>(static_cast<std::int64_t>(kd) + 1023) << 52;
  double s;
  std::memcpy(&s, &bits, sizeof(s));
  return y * s;
}

// out[i] = exp(x[i]) for n values (x <= 0 expected; others go through std::exp).
inline void ExpNonPositive(const double* x, double* out, int n) {
  using namespace fast_exp;
  int i = 0;
#if defined(__SSE2__)
  const __m128d inv_ln2 = _mm_set1_pd(kInvLn2), ln2_hi = _mm_set1_pd(kLn2Hi), ln2_lo = _mm_set1_pd(kLn2Lo);
  const __m128d p1 = _mm_set1_pd(kP1), p2 = _mm_set1_pd(kP2), p3 = _mm_set1_pd(kP3), p4 = _mm_set1_pd(kP4),
                p5 = _mm_set1_pd(kP5), one = _mm_set1_pd(1.0), two = _mm_set1_pd(2.0), lo_lim = _mm_set1_pd(kMin),
                zero = _mm_setzero_pd();
  const __m128i bias = _mm_set1_epi32(1023);
  for (; i + 1 < n; i += 2) {
    const __m128d v = _mm_loadu_pd(x + i);
    // Both in [kMin, 0] (false for NaN): packed; otherwise each value alone.
    const __m128d ok = _mm_and_pd(_mm_cmpge_pd(v, lo_lim), _mm_cmple_pd(v, zero));
    if (_mm_movemask_pd(ok) != 3) {
      out[i] = ExpNonPositive(x[i]);
      out[i + 1] = ExpNonPositive(x[i + 1]);
      continue;
    }
    const __m128i k = _mm_cvtpd_epi32(_mm_mul_pd(v, inv_ln2));  // nearest (default MXCSR rounding)
    const __m128d kd = _mm_cvtepi32_pd(k);
    const __m128d hi = _mm_sub_pd(v, _mm_mul_pd(kd, ln2_hi)), lo = _mm_mul_pd(kd, ln2_lo);
    const __m128d r = _mm_sub_pd(hi, lo);
    const __m128d t = _mm_mul_pd(r, r);
    const __m128d poly =
        _mm_add_pd(p1, _mm_mul_pd(t, _mm_add_pd(p2, _mm_mul_pd(t, _mm_add_pd(p3, _mm_mul_pd(t, _mm_add_pd(p4, _mm_mul_pd(t, p5))))))));
    const __m128d c = _mm_sub_pd(r, _mm_mul_pd(t, poly));
    const __m128d y =
        _mm_sub_pd(one, _mm_sub_pd(_mm_sub_pd(lo, _mm_div_pd(_mm_mul_pd(r, c), _mm_sub_pd(two, c))), hi));
    // 2^k: (k + 1023) << 52 in each 64-bit lane (k + 1023 > 0 here).
    const __m128i e = _mm_slli_epi64(_mm_unpacklo_epi32(_mm_add_epi32(k, bias), _mm_setzero_si128()), 52);
    _mm_storeu_pd(out + i, _mm_mul_pd(y, _mm_castsi128_pd(e)));
  }
#endif
  for (; i < n; ++i) out[i] = ExpNonPositive(x[i]);
}

}  // namespace nrslam::emdq_detail
