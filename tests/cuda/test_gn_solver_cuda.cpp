// CUDA vs CPU (the oracle) for the Gauss-Newton / PCG refinement solver, on the synthetic
// problems of tests/slam/test_gn_solver.cpp (src/core/slam/synthetic_refine.hpp).
// Tolerances: final cost within 1 % of the CPU's (measured ~1e-9 on an H100: both run the same
// double-precision steps, only sums are ordered differently), poses within 0.02 deg and 0.02 mm of
// each other, displacements within 0.05 mm; the CUDA cost never rises and equals EvaluateCost of
// the returned state.
#include <catch2/catch.hpp>
#include <cmath>

#include "../../src/core/slam/gn_solver.hpp"
#include "../../src/core/slam/synthetic_refine.hpp"
#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using namespace nrslam::slam;
using Catch::Detail::Approx;

namespace {

void CompareBackends(const SyntheticRefine& s, const GnOptions& o) {
  const Context cpu = test::CpuContext();
  const Context gpu = test::CudaContext();
  RefineState a = s.initial, b = s.initial;
  auto rc = SolveGaussNewton(cpu, s.problem, o, &a);
  auto rg = SolveGaussNewton(gpu, s.problem, o, &b);
  REQUIRE(rc.ok());
  REQUIRE(rg.ok());
  INFO("cpu: " << rc->BriefReport());
  INFO("cuda: " << rg->BriefReport());
  CHECK(rg->backend == BackendKind::kCuda);
  const double cc = EvaluateCost(s.problem, a), cg = EvaluateCost(s.problem, b);
  CHECK(cg == Approx(rg->final_cost).epsilon(1e-9));
  CHECK(rg->final_cost <= rg->initial_cost);
  CHECK(rg->initial_cost == Approx(rc->initial_cost).epsilon(1e-9));
  CHECK(std::abs(cg - cc) <= 0.01 * cc);
  const RefineErrors e = CompareRefine(a, b);
  CHECK(e.rotation_deg < 0.02);
  CHECK(e.translation < 2e-5);
  double dmax = 0;
  for (std::size_t i = 0; i < a.d.size(); ++i)
    dmax = std::max({dmax, std::abs(double(a.d[i].x) - b.d[i].x), std::abs(double(a.d[i].y) - b.d[i].y),
                     std::abs(double(a.d[i].z) - b.d[i].z)});
  CHECK(dmax < 5e-5);
}

}  // namespace

TEST_CASE("CUDA refinement solver matches the CPU oracle", "[cuda][slam][refine]") {
  SyntheticRefineOptions so;
  SECTION("noise, no outliers") {
    so.outlier_fraction = 0;
    CompareBackends(MakeSyntheticRefine(so), GnOptions{});
  }
  SECTION("noise and 10 % outliers, Huber") { CompareBackends(MakeSyntheticRefine(so), GnOptions{}); }
  SECTION("least squares") {
    so.huber_delta = 0;
    CompareBackends(MakeSyntheticRefine(so), GnOptions{});
  }
  SECTION("joint pose handling") {
    GnOptions o;
    o.pose_handling = PoseHandling::kJoint;
    CompareBackends(MakeSyntheticRefine(so), o);
  }
  SECTION("hard start with rejected steps") {
    so.init_rotation_deg = 10;
    so.init_translation = 0.015;
    so.seed = 3;
    GnOptions o;
    o.initial_lambda = 1e-12;
    o.min_lambda = 1e-12;
    o.max_iterations = 10;
    CompareBackends(MakeSyntheticRefine(so), o);
  }
  SECTION("larger problem: 40 x 30 nodes, 2000 matches") {
    so.nodes_x = 40;
    so.nodes_y = 30;
    so.num_matches = 2000;
    CompareBackends(MakeSyntheticRefine(so), GnOptions{});
  }
}

TEST_CASE("CUDA refinement solver rejects bad input before any device work", "[cuda][slam][refine]") {
  const Context gpu = test::CudaContext();
  SyntheticRefine s = MakeSyntheticRefine();
  s.problem.matches[17].node[3] = 1000;
  RefineState st = s.initial;
  auto r = SolveGaussNewton(gpu, s.problem, GnOptions{}, &st);
  REQUIRE_FALSE(r.ok());
  CHECK(r.status().code() == StatusCode::kOutOfRange);
  CHECK(r.status().message().find("matches[17].node[3]") != std::string::npos);
}

TEST_CASE("The exact Cholesky linear solver is CPU only: a CUDA context says so", "[cuda][slam][refine]") {
  const Context gpu = test::CudaContext();
  const SyntheticRefine s = MakeSyntheticRefine();
  GnOptions o;
  o.linear_solver = GnLinearSolver::kCholesky;
  RefineState st = s.initial;
  auto r = SolveGaussNewton(gpu, s.problem, o, &st);
  REQUIRE_FALSE(r.ok());
  CHECK(r.status().code() == StatusCode::kUnavailable);
  CHECK(r.status().message().find("CPU backend only") != std::string::npos);
  bool unchanged = true;  // nothing changed
  for (std::size_t i = 0; i < st.d.size(); ++i)
    unchanged = unchanged && st.d[i].x == s.initial.d[i].x && st.d[i].y == s.initial.d[i].y && st.d[i].z == s.initial.d[i].z;
  CHECK(unchanged);
  // The pipeline refuses it when created, not at the first frame; auto resolves to GN/PCG there.
  StereoSlamOptions so = StereoSlamOptions::Default();
  so.refine.solver = RefineSolver::kGaussNewtonCholesky;
  sim::TissueSceneOptions to;
  auto scene = sim::TissueScene::Create(test::CpuContext(), to);
  REQUIRE(scene.ok());
  auto slam = StereoSlam::Create(gpu, scene->rig(), so);
  REQUIRE_FALSE(slam.ok());
  CHECK(slam.status().code() == StatusCode::kUnavailable);
  CHECK(slam.status().message().find("gn-cholesky") != std::string::npos);
  CHECK(ResolveRefineSolver(RefineSolver::kAuto, gpu) == RefineSolver::kGaussNewtonPcg);
}
