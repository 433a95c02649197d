// The EMDQ graph-weight exp (two values per SSE2 register) against std::exp: within one ulp on
// [-708, 0], exactly 1 at 0, the same bits whatever a value's position in the array (packed lanes and
// scalar tail), std::exp itself below -708 and for non-finite or positive input.
#include <catch2/catch.hpp>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <random>
#include <vector>

#include "../../src/core/emdq/fast_exp.hpp"

namespace {
std::int64_t Ulps(double a, double b) {
  std::int64_t ia, ib;
  std::memcpy(&ia, &a, sizeof(a));
  std::memcpy(&ib, &b, sizeof(b));
  return ia > ib ? ia - ib : ib - ia;
}
}  // namespace

TEST_CASE("emdq fast exp is within one ulp of std::exp and position independent", "[emdq]") {
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> u(0, 1);
  const int n = 200001;  // odd: a scalar tail
  std::vector<double> x(n), y(n);
  for (int i = 0; i < n; ++i) {
    const double v = u(rng);
    x[i] = i % 3 == 0 ? -708.0 * v : (i % 3 == 1 ? -40.0 * v : -v * v);
  }
  x[0] = 0.0;
  x[1] = -0.0;
  x[2] = -708.0;
  x[3] = -709.5;  // below the packed range: std::exp
  x[4] = -1e-300;
  x[5] = 1.5;     // positive: std::exp
  x[6] = -std::numeric_limits<double>::infinity();
  x[7] = std::numeric_limits<double>::quiet_NaN();
  nrslam::emdq_detail::ExpNonPositive(x.data(), y.data(), n);
  std::int64_t worst = 0;
  int differ = 0;
  for (int i = 0; i < n; ++i) {
    if (std::isnan(x[i])) {
      CHECK(std::isnan(y[i]));
      continue;
    }
    const std::int64_t d = Ulps(y[i], std::exp(x[i]));
    worst = std::max(worst, d);
    differ += d != 0;
    // Scalar entry point: the same bits.
    const double s = nrslam::emdq_detail::ExpNonPositive(x[i]);
    CHECK(std::memcmp(&s, &y[i], sizeof(s)) == 0);
  }
  CHECK(worst <= 1);
  CHECK(differ < n / 5);
  CHECK(y[0] == 1.0);
  CHECK(y[1] == 1.0);
  CHECK(y[3] == std::exp(-709.5));
  CHECK(y[5] == std::exp(1.5));
  CHECK(y[6] == 0.0);
  // Shifting the array by one moves every value between a packed lane and the other: same bits.
  std::vector<double> y2(n - 1);
  nrslam::emdq_detail::ExpNonPositive(x.data() + 1, y2.data(), n - 1);
  for (int i = 1; i < n; ++i)
    if (!std::isnan(x[i])) CHECK(std::memcmp(&y2[i - 1], &y[i], sizeof(double)) == 0);
}
