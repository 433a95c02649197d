// The exact linear solver of the CPU Gauss-Newton refinement (GnLinearSolver::kCholesky,
// src/backends/cpu/refine_node_cholesky.hpp) against the matrix-free PCG solver run to a tight
// tolerance and against Ceres, on the synthetic problems of test_gn_solver.cpp (20 x 15 node grid,
// 500 matches on 4-8 nodes each, 1097 ARAP edges).
//
// Tolerances (from the runs that set them, with margin): the damped step of one iteration equals a
// PCG solve to 1e-12 within float rounding of the displacements (RefineState stores floats: 6e-8
// relative, ~1e-10 m here), and its rotation within 1e-5 deg (measured 1.2e-6: the rotation against
// a rotation-shaped displacement field is the weakly determined direction of this energy). The
// converged cost equals the tight PCG's to 1e-9 relative and Ceres' (Eigen sparse normal Cholesky)
// to 1e-6; Ceres stops at its function tolerance (1e-6), which along that weak direction leaves its
// displacements 13-25 um RMS from the other two (measured), hence 5e-5 m.
#include <catch2/catch.hpp>
#include <cmath>

#include "../../src/core/slam/ceres_refine.hpp"
#include "../../src/core/slam/gn_solver.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "../../src/core/slam/synthetic_refine.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using namespace nrslam::slam;
using Catch::Detail::Approx;

namespace {

SyntheticRefine Problem(double noise, double outliers, std::uint64_t seed = 1) {
  SyntheticRefineOptions o;
  o.noise = noise;
  o.outlier_fraction = outliers;
  o.seed = seed;
  return MakeSyntheticRefine(o);
}

GnOptions Cholesky() {
  GnOptions o;
  o.linear_solver = GnLinearSolver::kCholesky;
  return o;
}

GnOptions TightPcg() {
  GnOptions o;
  o.pcg_iterations = 3000;
  o.pcg_tolerance = 1e-12;
  return o;
}

double MaxDisplacementDiff(const RefineState& a, const RefineState& b) {
  double m = 0;
  for (std::size_t i = 0; i < a.d.size(); ++i)
    m = std::max({m, std::abs(double(a.d[i].x) - b.d[i].x), std::abs(double(a.d[i].y) - b.d[i].y),
                  std::abs(double(a.d[i].z) - b.d[i].z)});
  return m;
}

}  // namespace

TEST_CASE("GN/Cholesky: one iteration takes the exact damped step", "[slam][refine][cholesky]") {
  const Context ctx = test::CpuContext();
  // The hard start makes the step large (10 deg, 15 mm); with and without the robust loss, with
  // the default damping and with almost none.
  SyntheticRefineOptions so;
  so.init_rotation_deg = 10;
  so.init_translation = 0.015;
  so.seed = 3;
  const SyntheticRefine s = MakeSyntheticRefine(so);
  for (double huber : {s.problem.huber_delta, 0.0}) {
    for (double lambda0 : {1e-4, 1e-12}) {
      SyntheticRefine t = s;
      t.problem.huber_delta = huber;
      GnOptions oc = Cholesky(), op = TightPcg();
      for (GnOptions* o : {&oc, &op}) {
        o->max_iterations = 1;
        o->initial_lambda = lambda0;
        o->min_lambda = std::min(o->min_lambda, lambda0);
      }
      RefineState a = t.initial, b = t.initial;
      auto ra = SolveGaussNewton(ctx, t.problem, oc, &a);
      auto rb = SolveGaussNewton(ctx, t.problem, op, &b);
      REQUIRE(ra.ok());
      REQUIRE(rb.ok());
      INFO("huber " << huber << ", lambda " << lambda0 << ": " << ra->BriefReport() << " | " << rb->BriefReport());
      REQUIRE(ra->accepted_steps == 1);
      REQUIRE(rb->accepted_steps == 1);
      CHECK(ra->pcg_iterations_total == 0);
      CHECK(ra->linear_solver == GnLinearSolver::kCholesky);
      const RefineErrors e = CompareRefine(a, b);
      CHECK(e.rotation_deg < 1e-5);
      CHECK(e.translation < 1e-10);
      CHECK(MaxDisplacementDiff(a, b) < 1e-9);
      CHECK(ra->final_cost == Approx(rb->final_cost).epsilon(1e-9));
    }
  }
}

TEST_CASE("GN/Cholesky reaches the minimum of a tight PCG solve and of Ceres", "[slam][refine][cholesky]") {
  const Context ctx = test::CpuContext();
  for (double outliers : {0.0, 0.1}) {
    const SyntheticRefine s = Problem(2e-4, outliers, 5);
    RefineState chol = s.initial, pcg = s.initial, ceres = s.initial;
    GnOptions oc = Cholesky();
    oc.max_iterations = 15;
    oc.function_tolerance = 1e-12;
    GnOptions op = TightPcg();
    op.max_iterations = 40;
    op.function_tolerance = 1e-12;
    auto rc = SolveGaussNewton(ctx, s.problem, oc, &chol);
    auto rp = SolveGaussNewton(ctx, s.problem, op, &pcg);
    REQUIRE(rc.ok());
    REQUIRE(rp.ok());
    CeresRefineOptions co;
    co.linear_solver = CeresLinearSolver::kEigenSparse;
    co.max_iterations = 50;
    auto rs = SolveCeres(s.problem, co, &ceres);
    REQUIRE(rs.ok());
    INFO("outliers " << outliers << ": " << rc->BriefReport() << " | " << rp->BriefReport() << " | Ceres "
                     << rs->final_cost);
    CHECK(rc->final_cost == Approx(rp->final_cost).epsilon(1e-9));
    CHECK(rc->final_cost == Approx(rs->final_cost).epsilon(1e-6));
    CHECK(rc->final_cost <= rs->final_cost * (1 + 1e-9));
    CHECK(CompareRefine(chol, pcg).displacement_rms < 1e-8);
    CHECK(CompareRefine(chol, ceres).displacement_rms < 5e-5);
    // Exact steps: no more accepted steps than the tight PCG takes (after the minimum, both reject
    // steps until max_iterations: the float displacements cannot lower the cost further).
    CHECK(rc->accepted_steps <= rp->accepted_steps);
  }
}

TEST_CASE("GN/Cholesky: the cost never increases and the threads do not change the answer",
          "[slam][refine][cholesky]") {
  SyntheticRefineOptions so;
  so.init_rotation_deg = 10;
  so.init_translation = 0.015;
  so.seed = 3;
  const SyntheticRefine s = MakeSyntheticRefine(so);
  double prev = EvaluateCost(s.problem, s.initial);
  for (int it = 1; it <= 8; ++it) {
    GnOptions o = Cholesky();
    o.max_iterations = it;
    o.initial_lambda = 1e-12;
    o.min_lambda = 1e-12;
    o.function_tolerance = 0;
    RefineState st = s.initial;
    auto r = SolveGaussNewton(test::CpuContext(), s.problem, o, &st);
    REQUIRE(r.ok());
    const double c = EvaluateCost(s.problem, st);
    CHECK(c == Approx(r->final_cost).epsilon(1e-12));
    CHECK(c <= prev);
    prev = c;
  }
  CHECK(prev < 0.1 * EvaluateCost(s.problem, s.initial));
  RefineState a = s.initial, b = s.initial;
  auto ra = SolveGaussNewton(Context::Cpu(1), s.problem, Cholesky(), &a);
  auto rb = SolveGaussNewton(test::CpuContext(), s.problem, Cholesky(), &b);
  REQUIRE(ra.ok());
  REQUIRE(rb.ok());
  CHECK(ra->final_cost == rb->final_cost);
  CHECK(a.d.front().x == b.d.front().x);
}

TEST_CASE("GN/Cholesky: nodes without edges, a node named twice, no prior", "[slam][refine][cholesky]") {
  const Context ctx = test::CpuContext();
  const SyntheticRefine base = Problem(2e-4, 0.1, 7);
  auto compare = [&](const RefineProblem& p, const RefineState& init) {
    RefineState a = init, b = init;
    GnOptions oc = Cholesky(), op = TightPcg();
    oc.max_iterations = op.max_iterations = 3;
    auto ra = SolveGaussNewton(ctx, p, oc, &a);
    auto rb = SolveGaussNewton(ctx, p, op, &b);
    REQUIRE(ra.ok());
    REQUIRE(rb.ok());
    INFO(ra->BriefReport() << " | " << rb->BriefReport());
    CHECK(ra->final_cost <= ra->initial_cost);
    CHECK(ra->final_cost == Approx(rb->final_cost).epsilon(1e-7));
    CHECK(MaxDisplacementDiff(a, b) < 1e-8);
  };
  SECTION("isolated nodes (no match, no ARAP edge)") {
    RefineProblem p = base.problem;
    RefineState init = base.initial;
    for (int k = 0; k < 5; ++k) {
      p.displacement_init.push_back({0.001f, 0, 0});
      init.d.push_back({0.001f, 0, 0});
    }
    p.num_nodes += 5;
    compare(p, init);
  }
  SECTION("a match that names one node in two slots") {
    RefineProblem p = base.problem;
    for (int m = 0; m < 20; ++m) {
      MatchEdge& e = p.matches[static_cast<std::size_t>(m)];
      for (int k = 1; k < kMaxEdgeNodes; ++k)
        if (e.node[k] < 0) {
          e.node[k] = e.node[0];
          e.w[k] = 0.5f * e.w[0];
          break;
        }
    }
    compare(p, base.initial);
  }
  SECTION("no displacement prior (the damping alone keeps the system definite)") {
    RefineProblem p = base.problem;
    p.prior = 0;
    compare(p, base.initial);
  }
}

TEST_CASE("GN/Cholesky: option checks", "[slam][refine][cholesky]") {
  GnOptions o;
  o.linear_solver = static_cast<GnLinearSolver>(7);
  CHECK(o.Validate().code() == StatusCode::kInvalidArgument);
  CHECK(o.Validate().message().find("linear_solver") != std::string::npos);
  CHECK(ToString(GnLinearSolver::kCholesky) == "cholesky");
  CHECK(ToString(GnLinearSolver::kPcg) == "pcg");
  auto parsed = ParseRefineSolver("gn-cholesky");
  REQUIRE(parsed.ok());
  CHECK(*parsed == RefineSolver::kGaussNewtonCholesky);
  CHECK(ToString(RefineSolver::kGaussNewtonCholesky) == "gn-cholesky");
}
