// CPU vs CUDA equivalence with EmdqOptions::Rigid(): the local projective refinement runs on the host
// after the device EM loop (as the affine one), so the decisions must agree.
#include <catch2/catch.hpp>

#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

TEST_CASE("emdq cuda matches cpu with the Rigid preset (local projective refinement)", "[cuda][emdq]") {
  for (int dims : {2, 3}) {
    for (double ratio : {0.5, 0.8}) {
      SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
      so.num_matches = 800;
      so.outlier_ratio = ratio;
      so.seed = 23;
      const auto m = MakeSyntheticMatches(so, dims);
      EmdqOptions o = EmdqOptions::Rigid();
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
      INFO("dims " << dims << " ratio " << ratio << " " << rc.status().ToString() << " " << rg.status().ToString());
      REQUIRE(rc.ok() == rg.ok());
      if (!rc.ok()) continue;
      CHECK(rg->backend == BackendKind::kCuda);
      CHECK(rc->r1p_inlier == rg->r1p_inlier);
      CHECK(rc->iterations == rg->iterations);
      CHECK(rc->inlier == rg->inlier);
      CHECK(rc->refine_iterations == rg->refine_iterations);
      REQUIRE(rc->refined_p.size() == rg->refined_p.size());
      const double H2 = rc->threshold * rc->threshold;
      for (std::size_t i = 0; i < rc->refined_p.size(); ++i) {
        REQUIRE(std::abs(rc->refined_p[i] - rg->refined_p[i]) < 1e-5);
        REQUIRE(std::abs(rc->refined_error2[i] - rg->refined_error2[i]) < 1e-5 * H2);
      }
    }
  }
}
