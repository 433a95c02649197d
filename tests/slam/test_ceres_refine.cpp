#include <catch2/catch.hpp>

#include <Eigen/Core>

#include "slam/ceres_refine.hpp"
#include "synthetic_problem.hpp"

using namespace nrslam;

namespace {
// Largest difference of the predicted camera-frame position R (c_m + sum_k w_k d_k) + t of the match
// points between a state and the truth (observable, unlike pose and displacements separately).
double NodePredictionError(const test::SyntheticRefine& s, const slam::RefineState& a, bool mean = false) {
  double worst = 0, sum = 0;
  auto pred = [](const slam::MatchEdge& m, const slam::RefineState& st) {
    const Eigen::Matrix3d R = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(st.R);
    Eigen::Vector3d x(m.c[0], m.c[1], m.c[2]);
    for (int k = 0; k < slam::kMaxEdgeNodes; ++k)
      if (m.node[k] >= 0) x += m.w[k] * Eigen::Vector3d(st.d[m.node[k]].x, st.d[m.node[k]].y, st.d[m.node[k]].z);
    return Eigen::Vector3d(R * x + Eigen::Vector3d(st.t[0], st.t[1], st.t[2]));
  };
  for (const auto& m : s.problem.matches) {
    const double e = (pred(m, a) - pred(m, s.truth)).norm();
    worst = std::max(worst, e);
    sum += e;
  }
  return mean ? sum / static_cast<double>(s.problem.matches.size()) : worst;
}
}  // namespace

TEST_CASE("Ceres refinement recovers pose and displacements of a synthetic problem", "[slam][refine]") {
  for (auto solver : {slam::CeresLinearSolver::kCgnr, slam::CeresLinearSolver::kEigenSparse,
                      slam::CeresLinearSolver::kSuiteSparse}) {
    auto s = test::MakeSyntheticRefine(20, 15, 0.005, 500, 5e-5, 0.0, 7);
    s.problem.lambda = 0.01;  // weak smoothing: the recovered field is the data's, not ARAP's
    slam::RefineState st = s.init;
    slam::CeresRefineOptions o;
    o.linear_solver = solver;
    o.max_iterations = 30;
    o.threads = 2;
    auto r = slam::SolveCeres(s.problem, o, &st);
    REQUIRE(r.ok());
    INFO("solver " << static_cast<int>(solver) << ": " << r->report);
    CHECK(r->final_cost < r->initial_cost);
    CHECK(r->final_cost == Catch::Detail::Approx(slam::EvaluateCost(s.problem, st)));
    // Pose and displacements share a translation gauge (only the weak prior fixes it): compare what
    // is observable, the predicted camera-frame positions of the nodes.
    CHECK(NodePredictionError(s, st) < 2e-4);  // 0.05 mm observation noise per axis, 500 matches
  }
}

TEST_CASE("Refinement never raises the cost it started from, also with outliers", "[slam][refine]") {
  for (std::uint64_t seed = 1; seed <= 5; ++seed) {
    auto s = test::MakeSyntheticRefine(12, 10, 0.005, 300, 1e-4, 0.2, seed);
    slam::RefineState st = s.init;
    slam::CeresRefineOptions o;
    o.max_iterations = 3;
    auto r = slam::SolveCeres(s.problem, o, &st);
    REQUIRE(r.ok());
    CHECK(r->final_cost <= r->initial_cost * (1 + 1e-9));
    // Starting at the optimum's neighbourhood (the truth) must not raise the cost either.
    slam::RefineState at_truth = s.truth;
    s.problem.displacement_init = s.truth.d;
    auto r2 = slam::SolveCeres(s.problem, o, &at_truth);
    REQUIRE(r2.ok());
    CHECK(r2->final_cost <= r2->initial_cost * (1 + 1e-6));
  }
}

TEST_CASE("Huber loss limits the effect of gross outliers", "[slam][refine]") {
  auto s = test::MakeSyntheticRefine(20, 15, 0.005, 500, 5e-5, 0.15, 11);
  s.problem.huber_delta = 5e-4;
  slam::CeresRefineOptions o;
  o.max_iterations = 30;
  slam::RefineState robust = s.init;
  REQUIRE(slam::SolveCeres(s.problem, o, &robust).ok());
  auto plain_problem = s.problem;
  plain_problem.huber_delta = 0;
  slam::RefineState plain = s.init;
  REQUIRE(slam::SolveCeres(plain_problem, o, &plain).ok());
  CHECK(NodePredictionError(s, robust, true) < 0.5 * NodePredictionError(s, plain, true));
  CHECK(NodePredictionError(s, robust, true) < 3e-4);
}

TEST_CASE("Bad refinement problems are typed errors naming the edge", "[slam][refine]") {
  auto s = test::MakeSyntheticRefine(5, 4, 0.005, 40, 0, 0, 2);
  slam::CeresRefineOptions o;
  {
    auto p = s.problem;
    p.matches[3].node[0] = 99;
    slam::RefineState st = s.init;
    auto r = slam::SolveCeres(p, o, &st);
    CHECK(r.status().code() == StatusCode::kOutOfRange);
    CHECK(r.status().message().find("match edge 3") != std::string::npos);
  }
  {
    auto p = s.problem;
    p.matches[5].p[1] = std::nanf("");
    slam::RefineState st = s.init;
    auto r = slam::SolveCeres(p, o, &st);
    CHECK(r.status().code() == StatusCode::kInvalidArgument);
    CHECK(r.status().message().find("match edge 5") != std::string::npos);
  }
  {
    auto p = s.problem;
    p.matches[0].weight = 0;
    slam::RefineState st = s.init;
    CHECK(slam::SolveCeres(p, o, &st).status().code() == StatusCode::kInvalidArgument);
  }
  {
    auto p = s.problem;
    p.arap[2].b = p.arap[2].a;
    slam::RefineState st = s.init;
    auto r = slam::SolveCeres(p, o, &st);
    CHECK(r.status().code() == StatusCode::kOutOfRange);
    CHECK(r.status().message().find("ARAP edge 2") != std::string::npos);
  }
  {
    auto p = s.problem;
    p.matches.clear();
    slam::RefineState st = s.init;
    CHECK(slam::SolveCeres(p, o, &st).status().code() == StatusCode::kInvalidArgument);
  }
  {
    slam::RefineState st = s.init;
    st.d.pop_back();
    CHECK(slam::SolveCeres(s.problem, o, &st).status().code() == StatusCode::kInvalidArgument);
  }
}

#include "slam/gn_solver.hpp"
#include "support/test_support.hpp"

TEST_CASE("Gauss-Newton/PCG and Ceres reach the same cost on the same problems (within 1 %)", "[slam][refine]") {
  auto ctx = test::CpuContext();
  for (std::uint64_t seed : {3u, 4u, 5u}) {
    auto s = test::MakeSyntheticRefine(20, 15, 0.005, 500, 5e-5, 0.1, seed);
    slam::RefineState a = s.init, b = s.init;
    slam::CeresRefineOptions co;
    co.linear_solver = slam::CeresLinearSolver::kSuiteSparse;
    co.max_iterations = 20;
    auto rc = slam::SolveCeres(s.problem, co, &a);
    REQUIRE(rc.ok());
    slam::GnOptions go;
    go.max_iterations = 20;
    auto rg = slam::SolveGaussNewton(ctx, s.problem, go, &b);
    REQUIRE(rg.ok());
    INFO("seed " << seed << ": ceres " << rc->final_cost << ", gn " << rg->final_cost);
    CHECK(rg->final_cost <= rc->final_cost * 1.01);
    CHECK(rc->final_cost <= rg->final_cost * 1.01);
  }
}
