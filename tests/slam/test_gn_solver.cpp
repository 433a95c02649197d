// The Gauss-Newton / PCG refinement solver (src/core/slam/gn_solver.hpp) on the CPU backend, on
// synthetic problems with known ground truth (src/core/slam/synthetic_refine.hpp): a 20 x 15 node
// grid at 5 mm, 500 matches on 4-8 nodes each, 1097 ARAP edges.
//
// Tolerances (from the runs that set them, with margin): the ground-truth errors are those of the
// energy's minimum, not of the solver (a tight reference solve lands on the same numbers):
//  - noise-free observations: rotation <= 0.1 deg, camera centre <= 0.1 mm, displacement RMS
//    <= 0.15 mm (the ARAP term smooths the true field a little; measured 0.035 deg, 0.04 mm, 0.09 mm);
//  - 0.2 mm noise + 10 % gross outliers (5-20 mm) with Huber: <= 0.5 deg, 0.5 mm, 0.45 mm
//    (measured 0.23 deg, 0.28 mm, 0.31 mm); without the robust loss the displacement error is
//    several times larger (measured 1.85 mm).
#include <catch2/catch.hpp>
#include <cmath>
#include <limits>

#include "../../src/core/slam/gn_solver.hpp"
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

// A tight solve: the energy's minimum to ~1e-9 relative cost.
RefineState Reference(const Context& ctx, const SyntheticRefine& s) {
  GnOptions o;
  o.max_iterations = 40;
  o.pcg_iterations = 300;
  o.pcg_tolerance = 1e-9;
  o.function_tolerance = 1e-12;
  RefineState st = s.initial;
  REQUIRE(SolveGaussNewton(ctx, s.problem, o, &st).ok());
  return st;
}

}  // namespace

TEST_CASE("Synthetic refinement problem has the documented shape", "[slam][refine]") {
  const SyntheticRefine s = Problem(2e-4, 0.1);
  CHECK(s.problem.num_nodes == 300);
  CHECK(s.problem.matches.size() == 500);
  CHECK(s.problem.arap.size() == 1097);
  int outliers = 0;
  for (std::size_t m = 0; m < s.problem.matches.size(); ++m) {
    const MatchEdge& e = s.problem.matches[m];
    int used = 0;
    double wsum = 0;
    for (int k = 0; k < kMaxEdgeNodes; ++k)
      if (e.node[k] >= 0) {
        ++used;
        wsum += e.w[k];
      }
    CHECK(used >= 4);
    CHECK(used <= 8);
    CHECK(wsum == Approx(1.0).epsilon(1e-5));
    outliers += s.outlier[m];
  }
  CHECK(outliers > 25);
  CHECK(outliers < 80);
  // Noise-free inliers fit the ground truth exactly.
  const SyntheticRefine clean = Problem(0, 0);
  double r[3];
  MatchResidual(clean.problem.matches[7], clean.truth, r);
  CHECK(std::abs(r[0]) + std::abs(r[1]) + std::abs(r[2]) < 1e-6);
}

TEST_CASE("GnOptions.Validate names the bad field", "[slam][refine]") {
  CHECK(GnOptions{}.Validate().ok());
  GnOptions o;
  o.pcg_iterations = 0;
  CHECK(o.Validate().code() == StatusCode::kInvalidArgument);
  CHECK(o.Validate().message().find("pcg_iterations") != std::string::npos);
  o = GnOptions{};
  o.pcg_tolerance = 1.5;
  CHECK(o.Validate().message().find("pcg_tolerance") != std::string::npos);
  o = GnOptions{};
  o.initial_lambda = -1;
  CHECK(o.Validate().message().find("initial_lambda") != std::string::npos);
  o = GnOptions{};
  o.max_iterations = 0;
  CHECK(o.Validate().message().find("max_iterations") != std::string::npos);
}

TEST_CASE("The reported final cost is EvaluateCost of the returned state", "[slam][refine]") {
  // A few matches and no outliers: the fit is nearly exact, so the residuals are small next to the
  // skinning terms w_k d_k. EvaluateCost once formed w_k d_k in float and differed from the solver's
  // double-precision cost by 2.5e-9 relative here.
  for (int matches : {500, 40}) {
    for (double outliers : {0.1, 0.0}) {
      SyntheticRefineOptions so;
      so.num_matches = matches;
      so.outlier_fraction = outliers;
      const SyntheticRefine s = MakeSyntheticRefine(so);
      RefineState st = s.initial;
      auto r = SolveGaussNewton(test::CpuContext(), s.problem, GnOptions{}, &st);
      REQUIRE(r.ok());
      INFO(matches << " matches, outliers " << outliers);
      CHECK(EvaluateCost(s.problem, st) == Approx(r->final_cost).epsilon(1e-12));
      CHECK(EvaluateCost(s.problem, s.initial) == Approx(r->initial_cost).epsilon(1e-12));
    }
  }
}

TEST_CASE("Pure rigid motion is recovered exactly", "[slam][refine]") {
  const Context ctx = test::CpuContext();
  SyntheticRefineOptions so;
  so.noise = 0;
  so.outlier_fraction = 0;
  so.displacement_amplitude = 0;
  so.init_displacement_noise = 0;
  const SyntheticRefine s = MakeSyntheticRefine(so);
  RefineState st = s.initial;
  GnOptions o;  // to convergence: the rotation vs rotation-shaped displacement direction is weak
  o.max_iterations = 20;
  o.pcg_iterations = 100;
  o.pcg_tolerance = 1e-8;
  o.function_tolerance = 0;
  auto r = SolveGaussNewton(ctx, s.problem, o, &st);
  REQUIRE(r.ok());
  const RefineErrors e = CompareRefine(st, s.truth);
  INFO(r->BriefReport() << "; rotation " << e.rotation_deg << " deg, centre " << e.translation * 1e3 << " mm, d rms "
                        << e.displacement_rms * 1e3 << " mm");
  CHECK(e.rotation_deg < 1e-4);
  CHECK(e.translation < 1e-6);
  CHECK(e.displacement_rms < 1e-6);
  CHECK(r->final_cost < 1e-6 * r->initial_cost);
}

TEST_CASE("Noise-free problem: the solver recovers the ground truth", "[slam][refine]") {
  const Context ctx = test::CpuContext();
  const SyntheticRefine s = Problem(0, 0);
  const RefineErrors e0 = CompareRefine(s.initial, s.truth);
  REQUIRE(e0.rotation_deg > 1.9);  // the start is 2 deg, ~4 mm and 0.9 mm RMS off
  RefineState st = s.initial;
  auto r = SolveGaussNewton(ctx, s.problem, GnOptions{}, &st);
  REQUIRE(r.ok());
  INFO(r->BriefReport());
  const RefineErrors e = CompareRefine(st, s.truth);
  INFO("rotation " << e.rotation_deg << " deg, centre " << e.translation * 1e3 << " mm, d rms "
                   << e.displacement_rms * 1e3 << " mm");
  CHECK(e.rotation_deg < 0.1);
  CHECK(e.translation < 1e-4);
  CHECK(e.displacement_rms < 1.5e-4);
  CHECK(r->backend == BackendKind::kCpu);
  CHECK(r->iterations <= 6);
  CHECK(r->pcg_iterations_total <= 6 * 20);
}

TEST_CASE("Noisy problem with outliers: GT within tolerance, Huber limits the outliers", "[slam][refine]") {
  const Context ctx = test::CpuContext();
  const SyntheticRefine s = Problem(2e-4, 0.1);
  RefineState huber = s.initial;
  auto r = SolveGaussNewton(ctx, s.problem, GnOptions{}, &huber);
  REQUIRE(r.ok());
  INFO(r->BriefReport());
  const RefineErrors e = CompareRefine(huber, s.truth);
  INFO("Huber: rotation " << e.rotation_deg << " deg, centre " << e.translation * 1e3 << " mm, d rms "
                          << e.displacement_rms * 1e3 << " mm");
  CHECK(e.rotation_deg < 0.5);
  CHECK(e.translation < 5e-4);
  CHECK(e.displacement_rms < 4.5e-4);
  // The default 6 iterations x 20 PCG reach the energy's minimum (tight reference) within 1e-4.
  const RefineState ref = Reference(ctx, s);
  const double ref_cost = EvaluateCost(s.problem, ref);
  CHECK(r->final_cost <= ref_cost * (1 + 1e-4));
  CHECK(CompareRefine(huber, ref).displacement_rms < 2e-5);

  SyntheticRefine ls = s;
  ls.problem.huber_delta = 0;  // plain least squares on the same data
  RefineState l2 = ls.initial;
  REQUIRE(SolveGaussNewton(ctx, ls.problem, GnOptions{}, &l2).ok());
  const RefineErrors el = CompareRefine(l2, s.truth);
  INFO("least squares: rotation " << el.rotation_deg << " deg, centre " << el.translation * 1e3 << " mm, d rms "
                                  << el.displacement_rms * 1e3 << " mm");
  CHECK(el.displacement_rms > 3 * e.displacement_rms);
  CHECK(el.translation > e.translation);
  // IRLS down-weights the outliers: their share of the final cost is what Huber allows (linear growth).
  double out_s = 0, out_rho = 0;
  for (std::size_t m = 0; m < s.problem.matches.size(); ++m) {
    if (!s.outlier[m]) continue;
    double res[3];
    MatchResidual(s.problem.matches[m], huber, res);
    const double sq = s.problem.matches[m].weight * (res[0] * res[0] + res[1] * res[1] + res[2] * res[2]);
    out_s += sq;
    out_rho += HuberRho(sq, s.problem.huber_delta);
  }
  CHECK(out_rho < 0.25 * out_s);
}

TEST_CASE("The cost never increases, iteration by iteration", "[slam][refine]") {
  const Context ctx = test::CpuContext();
  // A hard start (10 deg, 15 mm) with almost no damping makes early Gauss-Newton steps overshoot.
  SyntheticRefineOptions so;
  so.init_rotation_deg = 10;
  so.init_translation = 0.015;
  so.seed = 3;
  const SyntheticRefine s = MakeSyntheticRefine(so);
  for (PoseHandling ph : {PoseHandling::kSchur, PoseHandling::kJoint}) {
    DYNAMIC_SECTION(ToString(ph)) {
      double prev = EvaluateCost(s.problem, s.initial);
      int rejected = 0;
      for (int it = 1; it <= 10; ++it) {
        GnOptions o;
        o.pose_handling = ph;
        o.max_iterations = it;
        o.initial_lambda = 1e-12;
        o.min_lambda = 1e-12;
        o.function_tolerance = 0;
        RefineState st = s.initial;
        auto r = SolveGaussNewton(ctx, s.problem, o, &st);
        REQUIRE(r.ok());
        const double c = EvaluateCost(s.problem, st);
        CHECK(c == Approx(r->final_cost).epsilon(1e-9));
        CHECK(c <= prev);
        CHECK(r->final_cost <= r->initial_cost);
        rejected = r->iterations - r->accepted_steps;
        prev = c;
      }
      INFO("rejected steps in 10 iterations: " << rejected);
      CHECK(prev < 0.1 * EvaluateCost(s.problem, s.initial));
    }
  }
}

TEST_CASE("Schur and joint pose handling reach the same minimum", "[slam][refine]") {
  const Context ctx = test::CpuContext();
  const SyntheticRefine s = Problem(2e-4, 0.1, 5);
  GnOptions o;
  o.max_iterations = 15;
  o.pcg_iterations = 100;
  o.pcg_tolerance = 1e-8;
  RefineState a = s.initial, b = s.initial;
  o.pose_handling = PoseHandling::kSchur;
  auto ra = SolveGaussNewton(ctx, s.problem, o, &a);
  o.pose_handling = PoseHandling::kJoint;
  auto rb = SolveGaussNewton(ctx, s.problem, o, &b);
  REQUIRE(ra.ok());
  REQUIRE(rb.ok());
  CHECK(ra->final_cost == Approx(rb->final_cost).epsilon(1e-6));
  const RefineErrors e = CompareRefine(a, b);
  CHECK(e.rotation_deg < 1e-3);
  CHECK(e.displacement_rms < 1e-6);
}

TEST_CASE("Same answer with 1 and 2 threads", "[slam][refine]") {
  const SyntheticRefine s = Problem(2e-4, 0.1);
  RefineState a = s.initial, b = s.initial;
  auto ra = SolveGaussNewton(Context::Cpu(1), s.problem, GnOptions{}, &a);
  auto rb = SolveGaussNewton(test::CpuContext(), s.problem, GnOptions{}, &b);
  REQUIRE(ra.ok());
  REQUIRE(rb.ok());
  CHECK(ra->final_cost == rb->final_cost);  // fixed chunking: bit-identical
  CHECK(a.d.front().x == b.d.front().x);
}

TEST_CASE("Bad refinement inputs give typed errors naming the edge", "[slam][refine]") {
  const Context ctx = test::CpuContext();
  const SyntheticRefine s = Problem(2e-4, 0.1);
  auto expect = [&](const RefineProblem& p, const RefineState& init, StatusCode code, const std::string& where) {
    RefineState st = init;
    auto r = SolveGaussNewton(ctx, p, GnOptions{}, &st);
    REQUIRE_FALSE(r.ok());
    INFO(r.status().ToString());
    CHECK(r.status().code() == code);
    CHECK(r.status().message().find(where) != std::string::npos);
    REQUIRE(st.d.size() == init.d.size());  // untouched
    for (std::size_t i = 0; i < st.d.size(); ++i) CHECK(st.d[i].x == init.d[i].x);
    CHECK(st.R[0] == init.R[0]);
  };
  SECTION("node index out of range") {
    RefineProblem p = s.problem;
    p.matches[17].node[3] = 300;
    expect(p, s.initial, StatusCode::kOutOfRange, "matches[17].node[3] = 300");
    p = s.problem;
    p.arap[5].b = -2;
    expect(p, s.initial, StatusCode::kOutOfRange, "arap[5]");
  }
  SECTION("NaN observation") {
    RefineProblem p = s.problem;
    p.matches[42].p[1] = std::numeric_limits<float>::quiet_NaN();
    expect(p, s.initial, StatusCode::kInvalidArgument, "matches[42].p");
    p = s.problem;
    p.matches[3].c[0] = std::numeric_limits<float>::infinity();
    expect(p, s.initial, StatusCode::kInvalidArgument, "matches[3].c");
  }
  SECTION("weight <= 0") {
    RefineProblem p = s.problem;
    p.matches[9].weight = 0;
    expect(p, s.initial, StatusCode::kInvalidArgument, "matches[9].weight");
    p = s.problem;
    p.matches[9].weight = -0.5f;
    expect(p, s.initial, StatusCode::kInvalidArgument, "matches[9].weight");
    p = s.problem;
    p.arap[100].weight = -1;
    expect(p, s.initial, StatusCode::kInvalidArgument, "arap[100].weight");
    p = s.problem;
    p.matches[1].w[0] = std::numeric_limits<float>::quiet_NaN();
    expect(p, s.initial, StatusCode::kInvalidArgument, "matches[1].w[0]");
  }
  SECTION("empty problem") {
    RefineProblem p;
    RefineState st;
    expect(p, st, StatusCode::kInvalidArgument, "empty problem");
    p = s.problem;
    p.matches.clear();
    expect(p, s.initial, StatusCode::kInvalidArgument, "matches is empty");
  }
  SECTION("state and problem disagree") {
    RefineState st = s.initial;
    st.d.pop_back();
    expect(s.problem, st, StatusCode::kInvalidArgument, "RefineState.d has 299");
    st = s.initial;
    st.R[0] = 2;
    expect(s.problem, st, StatusCode::kInvalidArgument, "not a rotation");
    RefineProblem p = s.problem;
    p.displacement_init.resize(10);
    expect(p, s.initial, StatusCode::kInvalidArgument, "displacement_init has 10");
  }
  SECTION("bad options, null state, empty context") {
    GnOptions o;
    o.pcg_tolerance = 0;
    RefineState st = s.initial;
    auto r = SolveGaussNewton(ctx, s.problem, o, &st);
    CHECK(r.status().message().find("pcg_tolerance") != std::string::npos);
    CHECK(SolveGaussNewton(ctx, s.problem, GnOptions{}, nullptr).status().code() == StatusCode::kInvalidArgument);
    CHECK(SolveGaussNewton(Context{}, s.problem, GnOptions{}, &st).status().code() == StatusCode::kInvalidArgument);
  }
}

TEST_CASE("A time budget stops the CPU solve after the iteration in which it ran out", "[slam][refine]") {
  const SyntheticRefine s = Problem(2e-4, 0.1);
  for (GnLinearSolver ls : {GnLinearSolver::kPcg, GnLinearSolver::kCholesky}) {
    INFO(ToString(ls));
    GnOptions o;
    o.linear_solver = ls;
    RefineState full = s.initial;
    auto rf = SolveGaussNewton(test::CpuContext(), s.problem, o, &full);
    REQUIRE(rf.ok());
    REQUIRE(rf->iterations > 1);
    o.max_time_ms = 1e-9;  // gone before the first iteration ends: exactly one runs
    RefineState st = s.initial;
    auto r = SolveGaussNewton(test::CpuContext(), s.problem, o, &st);
    REQUIRE(r.ok());
    CHECK(r->iterations == 1);
    CHECK(r->termination == "max_time");
    CHECK(r->final_cost < r->initial_cost);
    CHECK(r->final_cost > rf->final_cost);
    CHECK(EvaluateCost(s.problem, st) == Approx(r->final_cost).epsilon(1e-12));
    o.max_time_ms = 1e6;  // never reached: the same answer as without a budget
    RefineState same = s.initial;
    auto rs = SolveGaussNewton(test::CpuContext(), s.problem, o, &same);
    REQUIRE(rs.ok());
    CHECK(rs->final_cost == rf->final_cost);
    CHECK(rs->termination == rf->termination);
  }
  GnOptions bad;
  bad.max_time_ms = -1;
  CHECK(bad.Validate().code() == StatusCode::kInvalidArgument);
  CHECK(bad.Validate().message().find("max_time_ms") != std::string::npos);
  bad.max_time_ms = std::numeric_limits<double>::quiet_NaN();
  CHECK(bad.Validate().message().find("max_time_ms") != std::string::npos);
}
