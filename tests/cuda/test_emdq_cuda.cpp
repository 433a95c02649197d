// CPU vs CUDA equivalence of EMDQ: same input and seed -> same masks; posteriors, residuals and field
// within stated tolerances (the block reductions on the device sum in a different order than the
// CPU's serial loop, so values agree to rounding, not bit for bit).
#include <catch2/catch.hpp>

#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {
constexpr double kPosteriorTol = 1e-6;   // absolute, on p in [0, 1]
constexpr double kErrorTolRel = 1e-6;    // relative to H^2, on e_m^2
constexpr double kFieldTolRel = 1e-6;    // relative to H, on mapped field points
}  // namespace

TEST_CASE("emdq cuda matches cpu on synthetic 2D and 3D sets", "[cuda][emdq]") {
  for (int dims : {2, 3}) {
    for (double ratio : {0.5, 0.85}) {
      for (int n : {500, 2000}) {
        SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
        so.num_matches = n;
        so.outlier_ratio = ratio;
        so.seed = 5 + n;
        const auto m = MakeSyntheticMatches(so, dims);
        EmdqOptions o;
        o.image_width = 800;
        o.image_height = 600;
        o.seed = 3;
        auto ecpu = Emdq::Create(test::CpuContext(), o).value();
        auto egpu = Emdq::Create(test::CudaContext(), o).value();
        std::vector<Eigen::Vector2d> a, b;
        for (std::size_t i = 0; i < m.x1.size(); ++i) {
          a.push_back(m.x1[i].head<2>());
          b.push_back(m.x2[i].head<2>());
        }
        auto rc = dims == 3 ? ecpu.Compute3D(m.x1, m.x2) : ecpu.Compute2D(a, b);
        auto rg = dims == 3 ? egpu.Compute3D(m.x1, m.x2) : egpu.Compute2D(a, b);
        INFO("dims " << dims << " ratio " << ratio << " n " << n << " " << rc.status().ToString() << " "
                     << rg.status().ToString());
        REQUIRE(rc.ok());
        REQUIRE(rg.ok());
        CHECK(rg->backend == BackendKind::kCuda);
        CHECK(rc->iterations == rg->iterations);
        CHECK(rc->r1p_inlier == rg->r1p_inlier);
        CHECK(rc->inlier == rg->inlier);
        const double H2 = rc->threshold * rc->threshold;
        for (int i = 0; i < n; ++i) {
          REQUIRE(std::abs(rc->p[i] - rg->p[i]) < kPosteriorTol);
          REQUIRE(std::abs(rc->error2[i] - rg->error2[i]) < kErrorTolRel * H2);
          REQUIRE(std::abs(rc->mu[i] - rg->mu[i]) < 1e-7);
        }
        // Field on a grid over the data.
        std::vector<Eigen::Vector3d> q;
        for (int y = 0; y <= 10; ++y)
          for (int x = 0; x <= 10; ++x)
            q.emplace_back(so.width * x / 10.0, so.height * y / 10.0, dims == 3 ? so.depth : 0.0);
        auto fc = ecpu.EvaluateField(q);
        auto fg = egpu.EvaluateField(q);
        REQUIRE(fc.ok());
        REQUIRE(fg.ok());
        for (std::size_t i = 0; i < q.size(); ++i) {
          REQUIRE(((*fc)[i].x_mapped - (*fg)[i].x_mapped).norm() < kFieldTolRel * rc->threshold);
          REQUIRE((*fc)[i].mu == Approx((*fg)[i].mu).epsilon(1e-7));
          REQUIRE((*fc)[i].uncertainty == Approx((*fg)[i].uncertainty).epsilon(1e-6));
        }
      }
    }
  }
}

TEST_CASE("emdq cuda reports the same typed failures", "[cuda][emdq]") {
  auto e = Emdq::Create(test::CudaContext()).value();
  SyntheticMatchOptions so;
  so.outlier_ratio = 1.0;
  const auto m = MakeSyntheticMatches(so, 2);
  std::vector<Eigen::Vector2d> a, b;
  for (std::size_t i = 0; i < m.x1.size(); ++i) {
    a.push_back(m.x1[i].head<2>());
    b.push_back(m.x2[i].head<2>());
  }
  auto r = e.Compute2D(a, b);
  REQUIRE(!r.ok());
  CHECK(r.status().code() == StatusCode::kNotConverged);
}

TEST_CASE("emdq cuda neighbour graph: tied distances and fewer matches than neighbours", "[cuda][emdq]") {
  // Matches on an integer lattice (many equal distances: the device kNN must break ties by index as
  // the host's) moved by a rotation and a shift, every 7th one an outlier; and a set smaller than
  // EmdqOptions::neighbours, where every match is every other one's neighbour.
  for (int side : {24, 5}) {
    std::vector<Eigen::Vector2d> a, b;
    const double c = std::cos(0.1), s = std::sin(0.1);
    for (int y = 0; y < side; ++y)
      for (int x = 0; x < side; ++x) {
        const Eigen::Vector2d p(20.0 * x + 40, 20.0 * y + 30);
        a.push_back(p);
        Eigen::Vector2d q(c * p.x() - s * p.y() + 12, s * p.x() + c * p.y() - 7);
        if (a.size() % 7 == 0) q += Eigen::Vector2d(90 + 3.0 * x, -60 - 2.0 * y);
        b.push_back(q);
      }
    INFO("side " << side << ", " << a.size() << " matches");
    EmdqOptions o;
    o.image_width = 640;
    o.image_height = 480;
    auto ecpu = Emdq::Create(test::CpuContext(), o).value();
    auto egpu = Emdq::Create(test::CudaContext(), o).value();
    auto rc = ecpu.Compute2D(a, b);
    auto rg = egpu.Compute2D(a, b);
    REQUIRE(rc.ok());
    REQUIRE(rg.ok());
    CHECK(rc->iterations == rg->iterations);
    CHECK(rc->inlier == rg->inlier);
    CHECK(rc->num_inliers >= static_cast<int>(a.size() * 6 / 7) - 1);
    const double H2 = rc->threshold * rc->threshold;
    for (std::size_t i = 0; i < a.size(); ++i) {
      REQUIRE(std::abs(rc->p[i] - rg->p[i]) < kPosteriorTol);
      REQUIRE(std::abs(rc->error2[i] - rg->error2[i]) < kErrorTolRel * H2);
    }
  }
}
