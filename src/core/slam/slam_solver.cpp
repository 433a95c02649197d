#include "slam/slam_solver.hpp"

#include "slam/ceres_refine.hpp"
#include "slam/gn_solver.hpp"

namespace nrslam::slam {

Expected<SlamSolver> SlamSolver::Create(const Context& ctx, const SlamSolverOptions& o) {
  if (o.solver == RefineSolver::kGaussNewtonCholesky && ctx.backend() != BackendKind::kCpu)
    return Unavailable("SlamSolver: gn-cholesky runs on the CPU backend only (on a " +
                       std::string(ToString(ctx.backend())) + " context use gn-pcg or auto)");
  return SlamSolver(ctx, o);
}


Expected<SlamSolveSummary> SlamSolver::Solve(const RefineProblem& p, RefineState* state) const {
  if (o_.solver == RefineSolver::kGaussNewtonPcg || o_.solver == RefineSolver::kGaussNewtonCholesky) {
    GnOptions go;
    go.max_iterations = o_.max_iterations;
    go.max_time_ms = o_.max_time_ms;
    if (o_.solver == RefineSolver::kGaussNewtonCholesky) go.linear_solver = GnLinearSolver::kCholesky;
    auto r = SolveGaussNewton(ctx_, p, go, state);
    if (!r.ok()) return r.status();
    SlamSolveSummary s;
    s.initial_cost = r->initial_cost;
    s.final_cost = r->final_cost;
    s.iterations = r->iterations;
    s.usable = true;
    s.ms = r->ms;
    s.solver = std::string(ToString(o_.solver));
    s.backend = r->backend;
    return s;
  }
  CeresRefineOptions co;
  co.max_iterations = o_.max_iterations;
  co.max_time_s = o_.max_time_ms / 1000.0;
  co.threads = o_.threads;
  switch (o_.solver) {
    case RefineSolver::kCeresCgnr: co.linear_solver = CeresLinearSolver::kCgnr; break;
    case RefineSolver::kCeresEigenSparse: co.linear_solver = CeresLinearSolver::kEigenSparse; break;
    case RefineSolver::kCeresSuiteSparse: co.linear_solver = CeresLinearSolver::kSuiteSparse; break;
    default: return Unavailable("SlamSolver: solver not available");
  }
  auto r = SolveCeres(p, co, state);
  if (!r.ok()) return r.status();
  SlamSolveSummary s;
  s.initial_cost = r->initial_cost;
  s.final_cost = r->final_cost;
  s.iterations = r->iterations;
  s.usable = r->usable;
  s.ms = r->ms;
  s.solver = std::string(ToString(o_.solver));
  s.backend = BackendKind::kCpu;
  return s;
}

}  // namespace nrslam::slam
