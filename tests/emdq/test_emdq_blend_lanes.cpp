// The CPU EM loop's blending shortcuts against the reference BlendOne, bit for bit: two matches per
// call (BlendLanes<2>) and the identity-cone skip of the sign-alignment tests, on neighbourhoods with
// small rotations (cone holds), large and opposite-hemisphere rotations (it does not), unused slots.
#include <catch2/catch.hpp>
#include <cmath>
#include <cstring>
#include <random>
#include <vector>

#include "../../src/core/emdq/emdq_kernels.hpp"

namespace ke = nrslam::kernels::emdq;

namespace {

ke::Dq RandomDq(std::mt19937& rng, double max_angle, bool flip) {
  std::uniform_real_distribution<double> u(-1, 1);
  double ax[3] = {u(rng), u(rng), u(rng)};
  const double na = std::sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]) + 1e-12;
  const double th = max_angle * 0.5 * (u(rng) + 1);
  double q[4] = {std::cos(th / 2), 0, 0, 0};
  for (int k = 0; k < 3; ++k) q[k + 1] = std::sin(th / 2) * ax[k] / na;
  const double s = (flip ? -1.0 : 1.0) * (1 + 0.1 * u(rng));  // non-unit, as EM blends are
  for (double& c : q) c *= s;
  return ke::DqFromRt(q, {u(rng), u(rng), u(rng)});
}

bool SameBits(const ke::Dq& a, const ke::Dq& b) { return std::memcmp(a.v, b.v, sizeof(a.v)) == 0; }

}  // namespace

TEST_CASE("emdq BlendLanes and the identity-cone shortcut reproduce BlendOne bit for bit", "[emdq]") {
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> u01(0, 1);
  const int n = 300, m2 = 24;
  // kind 0: all rotations < 30 degrees (cone everywhere); 1: up to 170 degrees; 2: small but some
  // opposite-hemisphere signs (-q).
  for (int kind : {0, 1, 2}) {
    std::vector<ke::Dq> dq(n);
    std::vector<double> p(n), mu(n);
    std::vector<std::uint8_t> cone(n);
    for (int j = 0; j < n; ++j) {
      const double max_angle = kind == 1 ? 170.0 * M_PI / 180 : 30.0 * M_PI / 180;
      dq[j] = RandomDq(rng, max_angle, kind == 2 && j % 7 == 0);
      p[j] = u01(rng) < 0.2 ? 1e-5 : u01(rng);
      mu[j] = 0.9 + 0.2 * u01(rng);
      cone[j] = ke::InIdentityCone(dq[j]);
    }
    std::vector<std::int32_t> ids(static_cast<std::size_t>(n) * m2);
    std::vector<double> kraw(ids.size());
    for (int i = 0; i < n; ++i)
      for (int k = 0; k < m2; ++k) {
        const std::size_t s = static_cast<std::size_t>(i) * m2 + k;
        ids[s] = u01(rng) < 0.1 ? -1 : static_cast<std::int32_t>(rng() % n);
        kraw[s] = ids[s] == i ? 0.0 : std::exp(-3 * u01(rng)) + 1e-8;
      }
    int cone_lanes = 0;
    for (bool align : {false, true}) {
      for (int i = 0; i + 1 < n; i += 2) {
        ke::Dq ref[2], got[2], got1;
        double ref_mu[2], got_mu[2], got1_mu;
        for (int l = 0; l < 2; ++l) {
          const std::size_t off = static_cast<std::size_t>(i + l) * m2;
          ke::BlendOne(ids.data() + off, kraw.data() + off, m2, p.data(), dq.data(), mu.data(), align, &ref[l],
                       &ref_mu[l]);
        }
        const std::int32_t* lid[2] = {ids.data() + static_cast<std::size_t>(i) * m2,
                                      ids.data() + static_cast<std::size_t>(i + 1) * m2};
        const double* lk[2] = {kraw.data() + static_cast<std::size_t>(i) * m2,
                               kraw.data() + static_cast<std::size_t>(i + 1) * m2};
        ke::Dq* od[2] = {&got[0], &got[1]};
        double* om[2] = {&got_mu[0], &got_mu[1]};
        ke::BlendLanes<2>(lid, lk, m2, p.data(), dq.data(), mu.data(), align, od, om, cone.data());
        ke::Dq* od1 = &got1;
        double* om1 = &got1_mu;
        ke::BlendLanes<1>(&lid[1], &lk[1], m2, p.data(), dq.data(), mu.data(), align, &od1, &om1, cone.data());
        for (int l = 0; l < 2; ++l) {
          CHECK(SameBits(got[l], ref[l]));
          CHECK(std::memcmp(&got_mu[l], &ref_mu[l], sizeof(double)) == 0);
          bool all_in = true;
          for (int k = 0; k < m2; ++k)
            if (lid[l][k] >= 0) all_in = all_in && cone[lid[l][k]];
          cone_lanes += all_in;
        }
        CHECK(SameBits(got1, ref[1]));
      }
    }
    if (kind == 0) CHECK(cone_lanes > 0);  // the shortcut was exercised
    if (kind == 2) CHECK(cone_lanes < n);  // and so was the full test
  }
  // Quaternions in the cone are pairwise less than 90 degrees apart: positive dot products.
  for (int t = 0; t < 2000; ++t) {
    const ke::Dq a = RandomDq(rng, 100.0 * M_PI / 180, false), b = RandomDq(rng, 100.0 * M_PI / 180, false);
    if (!ke::InIdentityCone(a) || !ke::InIdentityCone(b)) continue;
    CHECK(a.v[0] * b.v[0] + a.v[1] * b.v[1] + a.v[2] * b.v[2] + a.v[3] * b.v[3] > 0);
  }
}
