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

// The 2D matches (x, y of each point) of a synthetic set.
void Split2D(const SyntheticMatches& m, std::vector<Eigen::Vector2d>* a, std::vector<Eigen::Vector2d>* b) {
  for (std::size_t i = 0; i < m.x1.size(); ++i) {
    a->push_back(m.x1[i].head<2>());
    b->push_back(m.x2[i].head<2>());
  }
}
}  // namespace

namespace {
// The device paths of EMDQ (NRSLAM_EMDQ_CUDA_FUSED, NRSLAM_EMDQ_CUDA_EM): the default (R1P replay,
// graph and EM fused on the device, a warp per match), the single-block EM in the fused sequence,
// and the host-replay path with each cooperative EM kernel.
struct DevicePath {
  const char* name;
  const char* fused;
  const char* em;
};
constexpr DevicePath kDevicePaths[] = {{"fused, warp grid (default)", nullptr, nullptr},
                                       {"fused, single block", nullptr, "single"},
                                       {"host replay, thread grid", "0", "thread"},
                                       {"host replay, warp grid", "0", "warp"}};
}  // namespace

TEST_CASE("emdq cuda matches cpu on synthetic 2D and 3D sets", "[cuda][emdq]") {
  for (const DevicePath& path : kDevicePaths)
  for (int dims : {2, 3}) {
    for (double ratio : {0.5, 0.85}) {
      for (int n : {500, 2000}) {
        test::ScopedEnv env_fused("NRSLAM_EMDQ_CUDA_FUSED", path.fused);
        test::ScopedEnv env_em("NRSLAM_EMDQ_CUDA_EM", path.em);
        SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
        so.num_matches = n;
        so.outlier_ratio = ratio;
        so.seed = 5 + n;
        const auto m = MakeSyntheticMatches(so, dims);
        // The authors' normaliser (another initial posterior) on one of the 2D sets; the MATLAB
        // preset (graph weights times the R1P mask factor) on one of the 3D sets.
        EmdqOptions o = dims == 2 && n == 2000   ? EmdqOptions::AuthorsCpp()
                        : dims == 3 && n == 2000 ? EmdqOptions::AuthorsMatlab()
                                                 : EmdqOptions();
        o.image_width = 800;
        o.image_height = 600;
        o.seed = 3;
        auto ecpu = Emdq::Create(test::CpuContext(), o).value();
        auto egpu = Emdq::Create(test::CudaContext(), o).value();
        std::vector<Eigen::Vector2d> a, b;
        Split2D(m, &a, &b);
        auto rc = dims == 3 ? ecpu.Compute3D(m.x1, m.x2) : ecpu.Compute2D(a, b);
        auto rg = dims == 3 ? egpu.Compute3D(m.x1, m.x2) : egpu.Compute2D(a, b);
        INFO(path.name << ": dims " << dims << " ratio " << ratio << " n " << n << " " << rc.status().ToString()
                       << " " << rg.status().ToString());
        REQUIRE(rc.ok());
        REQUIRE(rg.ok());
        CHECK(rg->backend == BackendKind::kCuda);
        CHECK(rc->r1p_trials == rg->r1p_trials);
        CHECK(rc->r1p_ratio == rg->r1p_ratio);
        CHECK(rc->num_r1p_inliers == rg->num_r1p_inliers);
        CHECK(rc->iterations == rg->iterations);
        CHECK(rc->converged == rg->converged);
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
  for (const DevicePath& path : kDevicePaths) {
    test::ScopedEnv env_fused("NRSLAM_EMDQ_CUDA_FUSED", path.fused);
    test::ScopedEnv env_em("NRSLAM_EMDQ_CUDA_EM", path.em);
    INFO(path.name);
    auto e = Emdq::Create(test::CudaContext()).value();
    auto ec = Emdq::Create(test::CpuContext()).value();
    SyntheticMatchOptions so;
    so.outlier_ratio = 1.0;
    const auto m = MakeSyntheticMatches(so, 2);
    std::vector<Eigen::Vector2d> a, b;
    Split2D(m, &a, &b);
    auto r = e.Compute2D(a, b);
    auto rc = ec.Compute2D(a, b);
    REQUIRE(!r.ok());
    CHECK(r.status().code() == StatusCode::kNotConverged);
    // The same reason, with the same trial and rejection counts in the message.
    CHECK(r.status().message() == rc.status().message());
    // After a failure the object computes again (no state left on the device).
    SyntheticMatchOptions good;
    const auto g = MakeSyntheticMatches(good, 2);
    std::vector<Eigen::Vector2d> ga, gb;
    Split2D(g, &ga, &gb);
    auto r2 = e.Compute2D(ga, gb);
    auto rc2 = ec.Compute2D(ga, gb);
    REQUIRE(r2.ok());
    REQUIRE(rc2.ok());
    CHECK(r2->inlier == rc2->inlier);
  }
}

TEST_CASE("emdq cuda fused path: support window, scale check and small sets", "[cuda][emdq]") {
  // The replay's other branches: the local support window (n_req from the window's share) with
  // the distance-relative tolerance, trials rejected by the scale check (a strong global scaling
  // of the outliers' targets), and fewer matches than R1P trials (T = N).
  for (int variant = 0; variant < 3; ++variant) {
    SyntheticMatchOptions so;
    so.num_matches = variant == 2 ? 40 : 600;
    so.outlier_ratio = variant == 1 ? 0.7 : 0.6;
    so.seed = 11 + variant;
    auto m = MakeSyntheticMatches(so, 2);
    std::vector<Eigen::Vector2d> a, b;
    for (std::size_t i = 0; i < m.x1.size(); ++i) {
      a.push_back(m.x1[i].head<2>());
      Eigen::Vector2d q = m.x2[i].head<2>();
      if (variant == 1 && !m.inlier[i]) q = 8.0 * q;  // anchors among these fail the scale check
      b.push_back(q);
    }
    EmdqOptions o;
    o.image_width = 800;
    o.image_height = 600;
    if (variant == 0) {
      o.r1p_support_radius_px = 150;
      o.r1p_distance_tolerance = 0.05;
    }
    if (variant == 2) o.min_inliers = 5;
    INFO("variant " << variant);
    auto rc = Emdq::Create(test::CpuContext(), o).value().Compute2D(a, b);
    auto rg = Emdq::Create(test::CudaContext(), o).value().Compute2D(a, b);
    INFO(rc.status().ToString() << " / " << rg.status().ToString());
    REQUIRE(rc.ok() == rg.ok());
    if (!rc.ok()) {
      CHECK(rc.status().message() == rg.status().message());
      continue;
    }
    CHECK(rc->r1p_trials == rg->r1p_trials);
    CHECK(rc->r1p_inlier == rg->r1p_inlier);
    CHECK(rc->iterations == rg->iterations);
    CHECK(rc->inlier == rg->inlier);
    const double H2 = rc->threshold * rc->threshold;
    for (std::size_t i = 0; i < a.size(); ++i) {
      REQUIRE(std::abs(rc->p[i] - rg->p[i]) < kPosteriorTol);
      REQUIRE(std::abs(rc->error2[i] - rg->error2[i]) < kErrorTolRel * H2);
    }
  }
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
