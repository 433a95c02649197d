#include <Eigen/Geometry>
#include <algorithm>
#include <catch2/catch.hpp>
#include <limits>
#include <random>

#include "../../src/core/emdq/emdq_kernels.hpp"  // element functions under test
#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
namespace ke = nrslam::kernels::emdq;

namespace {

struct Score {
  double precision = 0, recall = 0;
};

Score Evaluate(const std::vector<std::uint8_t>& gt, const std::vector<std::uint8_t>& est) {
  int tp = 0, fp = 0, fn = 0;
  for (std::size_t i = 0; i < gt.size(); ++i) {
    if (est[i] && gt[i]) ++tp;
    if (est[i] && !gt[i]) ++fp;
    if (!est[i] && gt[i]) ++fn;
  }
  return {tp + fp > 0 ? double(tp) / (tp + fp) : 0.0, tp + fn > 0 ? double(tp) / (tp + fn) : 0.0};
}

Expected<EmdqResult> Run(Emdq& e, const SyntheticMatches& m, int dims) {
  if (dims == 3) return e.Compute3D(m.x1, m.x2);
  std::vector<Eigen::Vector2d> a(m.x1.size()), b(m.x2.size());
  for (std::size_t i = 0; i < a.size(); ++i) {
    a[i] = m.x1[i].head<2>();
    b[i] = m.x2[i].head<2>();
  }
  return e.Compute2D(a, b);
}

ke::Dq RandomDq(std::mt19937_64& rng, double* R_out, ke::V3* t_out) {
  std::normal_distribution<double> n(0, 1);
  Eigen::Quaterniond q(n(rng), n(rng), n(rng), n(rng));
  q.normalize();
  const Eigen::Matrix3d R = q.toRotationMatrix();
  double Rr[9];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) Rr[r * 3 + c] = R(r, c);
  double qq[4];
  ke::QuatFromRotation(Rr, qq);
  const ke::V3 t{n(rng), n(rng), n(rng)};
  if (R_out) std::copy(Rr, Rr + 9, R_out);
  if (t_out) *t_out = t;
  return ke::DqFromRt(qq, t);
}

}  // namespace

TEST_CASE("emdq dual quaternion round trip and warp", "[emdq]") {
  std::mt19937_64 rng(3);
  std::normal_distribution<double> n(0, 1);
  for (int c = 0; c < 200; ++c) {
    double R[9];
    ke::V3 t;
    const ke::Dq s = RandomDq(rng, R, &t);
    double R2[9];
    ke::RotationOf(s.v, R2);
    for (int k = 0; k < 9; ++k) REQUIRE(R2[k] == Approx(R[k]).margin(1e-12));
    const ke::V3 t2 = ke::TranslationOf(s);
    REQUIRE(t2.x == Approx(t.x).margin(1e-12));
    REQUIRE(t2.y == Approx(t.y).margin(1e-12));
    REQUIRE(t2.z == Approx(t.z).margin(1e-12));
    // Unit: r . d = 0.
    double rd = 0;
    for (int k = 0; k < 4; ++k) rd += s.v[k] * s.v[4 + k];
    REQUIRE(std::abs(rd) < 1e-12);
    const ke::V3 x{n(rng), n(rng), n(rng)};
    const ke::V3 y = ke::Warp(s, x);
    REQUIRE(y.x == Approx(R[0] * x.x + R[1] * x.y + R[2] * x.z + t.x).margin(1e-12));
    REQUIRE(y.y == Approx(R[3] * x.x + R[4] * x.y + R[5] * x.z + t.y).margin(1e-12));
    REQUIRE(y.z == Approx(R[6] * x.x + R[7] * x.y + R[8] * x.z + t.z).margin(1e-12));
  }
}

TEST_CASE("emdq Shepperd conversion is stable near 180 degrees", "[emdq]") {
  for (double ang : {M_PI - 1e-9, M_PI, 3.0, 1e-8}) {
    for (const Eigen::Vector3d& axis : {Eigen::Vector3d(1, 0, 0), Eigen::Vector3d(0, 1, 0), Eigen::Vector3d(0, 0, 1),
                                       Eigen::Vector3d(1, 2, -3).normalized()}) {
      const Eigen::Matrix3d R = Eigen::AngleAxisd(ang, axis).toRotationMatrix();
      double Rr[9], q[4], R2[9];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) Rr[r * 3 + c] = R(r, c);
      ke::QuatFromRotation(Rr, q);
      REQUIRE(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] == Approx(1.0).margin(1e-12));
      ke::RotationOf(q, R2);
      for (int k = 0; k < 9; ++k) REQUIRE(R2[k] == Approx(Rr[k]).margin(1e-9));
    }
  }
}

TEST_CASE("emdq Horn rotation fit recovers a rotation (3D) and the 2D closed form", "[emdq]") {
  std::mt19937_64 rng(13);
  std::normal_distribution<double> n(0, 1);
  for (int c = 0; c < 100; ++c) {
    double R[9];
    RandomDq(rng, R, nullptr);
    double A[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    for (int k = 0; k < 20; ++k) {
      const double s2[3] = {n(rng), n(rng), n(rng)};
      double s1[3];
      for (int r = 0; r < 3; ++r) s1[r] = R[r * 3] * s2[0] + R[r * 3 + 1] * s2[1] + R[r * 3 + 2] * s2[2];
      for (int r = 0; r < 3; ++r)
        for (int cc = 0; cc < 3; ++cc) A[r * 3 + cc] += s1[r] * s2[cc];
    }
    double Rf[9];
    ke::FitRotationHorn(A, Rf);
    for (int k = 0; k < 9; ++k) REQUIRE(Rf[k] == Approx(R[k]).margin(1e-9));
  }
  // 2D: 30 degrees about z.
  const double th = M_PI / 6;
  double A[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
  for (int k = 0; k < 10; ++k) {
    const double x = n(rng), y = n(rng);
    const double s1[3] = {std::cos(th) * x - std::sin(th) * y, std::sin(th) * x + std::cos(th) * y, 0};
    const double s2[3] = {x, y, 0};
    for (int r = 0; r < 3; ++r)
      for (int cc = 0; cc < 3; ++cc) A[r * 3 + cc] += s1[r] * s2[cc];
  }
  double R2[9];
  ke::FitRotation2D(A, R2);
  CHECK(R2[0] == Approx(std::cos(th)));
  CHECK(R2[3] == Approx(std::sin(th)));
}

TEST_CASE("emdq warp is invariant to the scale of the dual quaternion", "[emdq]") {
  std::mt19937_64 rng(5);
  for (int c = 0; c < 50; ++c) {
    ke::Dq s = RandomDq(rng, nullptr, nullptr);
    const ke::V3 x{0.3, -1.2, 2.0};
    const ke::V3 y = ke::Warp(s, x);
    for (double f : {0.1, 0.7, 3.0}) {
      ke::Dq t = s;
      for (double& v : t.v) v *= f;
      const ke::V3 y2 = ke::Warp(t, x);
      REQUIRE(y2.x == Approx(y.x).margin(1e-11));
      REQUIRE(y2.y == Approx(y.y).margin(1e-11));
      REQUIRE(y2.z == Approx(y.z).margin(1e-11));
    }
  }
}

TEST_CASE("emdq re-anchoring adds the translation exactly", "[emdq]") {
  std::mt19937_64 rng(7);
  for (int c = 0; c < 100; ++c) {
    ke::Dq s = RandomDq(rng, nullptr, nullptr);
    for (double& v : s.v) v *= 0.8;  // also for a non-unit blend
    const ke::V3 x{1.0, 2.0, -0.5};
    const ke::V3 y = ke::Warp(s, x);
    const ke::V3 delta{0.25, -3.0, 1.5};
    ke::Reanchor(s, delta);
    const ke::V3 y2 = ke::Warp(s, x);
    REQUIRE(y2.x == Approx(y.x + delta.x).margin(1e-11));
    REQUIRE(y2.y == Approx(y.y + delta.y).margin(1e-11));
    REQUIRE(y2.z == Approx(y.z + delta.z).margin(1e-11));
  }
}

TEST_CASE("emdq blending with sign alignment handles q and -q", "[emdq]") {
  std::mt19937_64 rng(9);
  ke::Dq a = RandomDq(rng, nullptr, nullptr);
  ke::Dq b = a;
  for (double& v : b.v) v = -v;  // the same transform
  const ke::Dq dqs[2] = {a, b};
  const double mu[2] = {1.0, 1.0}, p[2] = {1.0, 1.0}, kraw[2] = {1.0, 1.0};
  const std::int32_t ids[2] = {0, 1};
  ke::Dq out;
  double m = 0;
  ke::BlendOne(ids, kraw, 2, p, dqs, mu, true, &out, &m);
  const ke::V3 x{0.5, 0.1, -0.7};
  const ke::V3 ya = ke::Warp(a, x), yo = ke::Warp(out, x);
  REQUIRE(yo.x == Approx(ya.x).margin(1e-9));
  REQUIRE(yo.y == Approx(ya.y).margin(1e-9));
  REQUIRE(yo.z == Approx(ya.z).margin(1e-9));
  // Without alignment the blend cancels (the authors' behaviour).
  ke::BlendOne(ids, kraw, 2, p, dqs, mu, false, &out, &m);
  double nr = 0;
  for (int k = 0; k < 4; ++k) nr += out.v[k] * out.v[k];
  REQUIRE(nr < 1e-12);
}

TEST_CASE("emdq synthetic 2D: precision and recall >= 0.98 up to 85 % outliers", "[emdq]") {
  auto e = Emdq::Create(test::CpuContext(), [] {
    EmdqOptions o;
    o.image_width = 800;
    o.image_height = 600;
    return o;
  }());
  REQUIRE(e.ok());
  for (double ratio : {0.5, 0.7, 0.8, 0.85}) {
    for (int n : {500, 1500}) {
      SyntheticMatchOptions so;
      so.num_matches = n;
      so.outlier_ratio = ratio;
      so.seed = 11 + n;
      const auto m = MakeSyntheticMatches(so, 2);
      auto r = Run(*e, m, 2);
      INFO("ratio " << ratio << " N " << n << " " << r.status().ToString());
      REQUIRE(r.ok());
      const Score s = Evaluate(m.inlier, r->inlier);
      INFO("precision " << s.precision << " recall " << s.recall << " iterations " << r->iterations);
      CHECK(s.precision >= 0.98);
      CHECK(s.recall >= 0.98);
    }
  }
}

TEST_CASE("emdq synthetic 3D: precision and recall >= 0.98 up to 85 % outliers", "[emdq]") {
  auto e = Emdq::Create(test::CpuContext());
  REQUIRE(e.ok());
  // At 85 % outliers and N = 500 only 75 inliers cover the sheet (about 2 cm apart, near the
  // kernel radius): recall there is 0.96 (docs/emdq.md); the 0.98 target is checked from N = 1000.
  for (double ratio : {0.5, 0.7, 0.85}) {
    for (int n : {ratio < 0.8 ? 500 : 1000, 1500}) {
      SyntheticMatchOptions so = SyntheticMatchOptions3D();
      so.num_matches = n;
      so.outlier_ratio = ratio;
      so.seed = 21 + n;
      const auto m = MakeSyntheticMatches(so, 3);
      auto r = Run(*e, m, 3);
      INFO("ratio " << ratio << " N " << n << " " << r.status().ToString());
      REQUIRE(r.ok());
      const Score s = Evaluate(m.inlier, r->inlier);
      INFO("precision " << s.precision << " recall " << s.recall << " H " << r->threshold);
      CHECK(s.precision >= 0.98);
      CHECK(s.recall >= 0.98);
    }
  }
}

TEST_CASE("emdq authors' C++ preset also separates a 70 % outlier set", "[emdq]") {
  EmdqOptions o = EmdqOptions::AuthorsCpp();
  o.image_width = 800;
  o.image_height = 600;
  auto e = Emdq::Create(test::CpuContext(), o);
  REQUIRE(e.ok());
  SyntheticMatchOptions so;
  so.outlier_ratio = 0.7;
  const auto m = MakeSyntheticMatches(so, 2);
  auto r = Run(*e, m, 2);
  REQUIRE(r.ok());
  const Score s = Evaluate(m.inlier, r->inlier);
  INFO("precision " << s.precision << " recall " << s.recall);
  CHECK(s.precision >= 0.95);
  CHECK(s.recall >= 0.95);
}

TEST_CASE("emdq is deterministic for a seed and anchors every match", "[emdq]") {
  SyntheticMatchOptions so;
  so.outlier_ratio = 0.6;
  const auto m = MakeSyntheticMatches(so, 2);
  auto e1 = Emdq::Create(Context::Cpu(1)).value();
  auto e2 = Emdq::Create(Context::Cpu(2)).value();
  auto r1 = Run(e1, m, 2);
  auto r2 = Run(e2, m, 2);
  REQUIRE(r1.ok());
  REQUIRE(r2.ok());
  REQUIRE(r1->backend == BackendKind::kCpu);
  REQUIRE(r1->inlier == r2->inlier);
  REQUIRE(r1->p == r2->p);
  REQUIRE(r1->error2 == r2->error2);
  for (std::size_t i = 0; i < m.x1.size(); ++i) {
    ke::Dq s;
    std::copy(r1->dq[i].begin(), r1->dq[i].end(), s.v);
    const ke::V3 w = ke::Warp(s, {m.x2[i].x(), m.x2[i].y(), 0.0});
    REQUIRE(r1->mu[i] * w.x == Approx(m.x1[i].x()).margin(1e-6));
    REQUIRE(r1->mu[i] * w.y == Approx(m.x1[i].y()).margin(1e-6));
    REQUIRE(r1->error2_normalised[i] == Approx(r1->error2[i] / (r1->threshold * r1->threshold)));
    // 2D: only [r_w r_z | d_x d_y] are non-zero.
    REQUIRE(std::abs(r1->dq[i][1]) + std::abs(r1->dq[i][2]) + std::abs(r1->dq[i][4]) + std::abs(r1->dq[i][7]) < 1e-9);
  }
}

TEST_CASE("emdq dense field follows the true warp and its uncertainty grows away from matches", "[emdq]") {
  SyntheticMatchOptions so;
  so.outlier_ratio = 0.5;
  so.num_matches = 1500;
  const auto m = MakeSyntheticMatches(so, 2);
  EmdqOptions o;
  o.image_width = 800;
  o.image_height = 600;
  auto e = Emdq::Create(test::CpuContext(), o).value();
  auto r = Run(e, m, 2);
  REQUIRE(r.ok());
  std::vector<Eigen::Vector3d> q;
  for (double y = 100; y <= 500; y += 50)
    for (double x = 100; x <= 700; x += 50) q.emplace_back(x, y, 0);
  auto f = e.EvaluateField(q);
  REQUIRE(f.ok());
  std::vector<double> err;
  for (std::size_t i = 0; i < q.size(); ++i) err.push_back(((*f)[i].x_mapped - SyntheticWarp(so, 2, q[i])).norm());
  std::sort(err.begin(), err.end());
  // The field kernel (sigma = 22.4 px * scale = 43 px here) smooths a 20 px, 400 px-wavelength warp:
  // a few px of bias are expected where the warp bends most.
  INFO("median field error " << err[err.size() / 2] << " px, worst " << err.back() << " px");
  CHECK(err[err.size() / 2] < 3.0);
  CHECK(err.back() < 8.0);
  // Far outside the frame the uncertainty explodes, near the data it is small.
  std::vector<Eigen::Vector3d> far{{400, 300, 0}, {3000, 3000, 0}};
  auto g = e.EvaluateField(far).value();
  CHECK(g[0].uncertainty < 50);
  CHECK(g[1].uncertainty > 1e6);
  CHECK(std::isfinite(g[1].x_mapped.x()));
  // No queries: no samples, not an error (StereoSlam asks with the nodes in view, possibly none).
  auto none = e.EvaluateField(std::vector<Eigen::Vector3d>{});
  REQUIRE(none.ok());
  CHECK(none->empty());
}

TEST_CASE("emdq bad inputs give typed errors", "[emdq]") {
  auto e = Emdq::Create(test::CpuContext()).value();
  std::vector<Eigen::Vector2d> a(10, Eigen::Vector2d(1, 2)), b(10, Eigen::Vector2d(3, 4));
  auto r = e.Compute2D(a, b);
  REQUIRE(!r.ok());
  CHECK(r.status().code() == StatusCode::kInvalidArgument);
  CHECK_THAT(r.status().message(), Catch::Contains("fewer than the minimum"));

  a.assign(100, Eigen::Vector2d(1, 2));
  b.assign(100, Eigen::Vector2d(3, 4));
  r = e.Compute2D(a, b);
  REQUIRE(!r.ok());
  CHECK_THAT(r.status().message(), Catch::Contains("identical"));

  std::mt19937_64 rng(1);
  std::uniform_real_distribution<double> u(0, 800);
  for (auto& p : a) p = {u(rng), u(rng)};
  for (auto& p : b) p = {u(rng), u(rng)};
  a[37].x() = std::numeric_limits<double>::quiet_NaN();
  r = e.Compute2D(a, b);
  REQUIRE(!r.ok());
  CHECK_THAT(r.status().message(), Catch::Contains("match 37"));

  std::vector<Eigen::Vector2d> c(99);
  r = e.Compute2D(a, c);
  REQUIRE(!r.ok());
  CHECK(r.status().code() == StatusCode::kInvalidArgument);

  // Field before a successful compute.
  auto f = e.EvaluateField2D(std::vector<Eigen::Vector2d>{{1, 1}});
  CHECK(f.status().code() == StatusCode::kFailedPrecondition);

  auto bad = Emdq::Create(test::CpuContext(), [] {
    EmdqOptions o;
    o.threshold_px = -1;
    return o;
  }());
  REQUIRE(!bad.ok());
  CHECK_THAT(bad.status().message(), Catch::Contains("EmdqOptions.threshold_px"));
}

TEST_CASE("emdq 100 % outliers is a failure, not a success", "[emdq]") {
  auto e = Emdq::Create(test::CpuContext()).value();
  for (int dims : {2, 3}) {
    for (int n : {100, 500, 2000}) {
      SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
      so.num_matches = n;
      so.outlier_ratio = 1.0;
      so.seed = 99 + n;
      const auto m = MakeSyntheticMatches(so, dims);
      auto r = Run(e, m, dims);
      INFO("dims " << dims << " N " << n << (r.ok() ? " inliers " + std::to_string(r->num_inliers) : ""));
      REQUIRE(!r.ok());
      CHECK(r.status().code() == StatusCode::kNotConverged);
    }
  }
}

TEST_CASE("emdq random, duplicated and degenerate inputs never crash or return NaN", "[emdq]") {
  auto e = Emdq::Create(test::CpuContext()).value();
  std::mt19937_64 rng(77);
  std::uniform_real_distribution<double> u(0, 100);
  int successes = 0;
  for (int c = 0; c < 60; ++c) {
    const int n = 15 + c;
    std::vector<Eigen::Vector2d> a(n), b(n);
    for (int i = 0; i < n; ++i) {
      a[i] = {u(rng), u(rng)};
      // Mostly a shifted copy, with duplicates and a few collinear points.
      b[i] = (i % 3 == 0) ? a[i] + Eigen::Vector2d(5, -3) : (i % 3 == 1 ? Eigen::Vector2d(u(rng), 50) : a[0]);
    }
    auto r = e.Compute2D(a, b);
    if (!r.ok()) {
      CHECK((r.status().code() == StatusCode::kNotConverged || r.status().code() == StatusCode::kInvalidArgument));
      continue;
    }
    ++successes;
    for (int i = 0; i < n; ++i) {
      REQUIRE(std::isfinite(r->p[i]));
      REQUIRE(std::isfinite(r->error2[i]));
      REQUIRE(std::isfinite(r->mu[i]));
    }
    REQUIRE(r->num_inliers >= e.options().min_inliers);
    auto f = e.EvaluateField2D(std::vector<Eigen::Vector2d>{{50, 50}, {-1e4, 1e4}});
    REQUIRE(f.ok());
    for (const auto& s : *f) REQUIRE(std::isfinite(s.x_mapped.x()));
  }
  WARN("random small inputs: " << successes << " of 60 runs succeeded, the others failed with a typed status");
}

TEST_CASE("emdq final decision threshold: 0 and H give the EM rule, a tighter one keeps only close matches", "[emdq]") {
  EmdqOptions bad;
  bad.decision_threshold_px = -1;
  auto eb = Emdq::Create(test::CpuContext(), bad);
  REQUIRE(!eb.ok());
  CHECK(eb.status().code() == StatusCode::kInvalidArgument);
  CHECK_THAT(eb.status().message(), Catch::Contains("decision_threshold_px"));
  bad = EmdqOptions{};
  bad.decision_threshold_rel_3d = std::numeric_limits<double>::quiet_NaN();
  CHECK_THAT(Emdq::Create(test::CpuContext(), bad).status().message(), Catch::Contains("decision_threshold_rel_3d"));

  for (int dims : {2, 3}) {
    SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
    so.num_matches = 600;
    so.outlier_ratio = 0.5;
    so.seed = 3;
    const SyntheticMatches m = MakeSyntheticMatches(so, dims);
    EmdqOptions o;
    o.image_width = 800;
    o.image_height = 600;
    auto e0 = Emdq::Create(test::CpuContext(), o).value();
    const auto r0 = Run(e0, m, dims).value();
    // Hd = H explicitly: the same decision as the default.
    EmdqOptions oh = o;
    oh.decision_threshold_px = o.threshold_px;
    oh.decision_threshold_rel_3d = o.threshold_rel_3d;
    auto eh = Emdq::Create(test::CpuContext(), oh).value();
    const auto rh = Run(eh, m, dims).value();
    CHECK(rh.inlier == r0.inlier);
    // Hd = H / 4: a subset of the default inliers, each with e < Hd; the EM quantities are unchanged.
    EmdqOptions ot = o;
    ot.decision_threshold_px = o.threshold_px / 4;
    ot.decision_threshold_rel_3d = o.threshold_rel_3d / 4;
    auto et = Emdq::Create(test::CpuContext(), ot).value();
    const auto rt = Run(et, m, dims).value();
    const double hd = r0.threshold / 4;
    int kept = 0;
    for (std::size_t i = 0; i < rt.inlier.size(); ++i) {
      CHECK(rt.p[i] == r0.p[i]);
      if (rt.inlier[i]) {
        ++kept;
        CHECK(r0.inlier[i]);
        CHECK(rt.error2[i] < hd * hd);
      } else if (r0.inlier[i]) {
        CHECK(rt.error2[i] >= hd * hd);
      }
    }
    CHECK(kept > 0);
    CHECK(kept <= r0.num_inliers);
  }
}
