// Internal: the refinement solver of StereoSlam, chosen by SlamRefineOptions::solver (Ceres on the
// host, or Gauss-Newton / PCG on the context's backend).
#pragma once

#include <string>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "slam/refine_problem.hpp"

namespace nrslam::slam {

struct SlamSolverOptions {
  RefineSolver solver = RefineSolver::kCeresCgnr;
  int max_iterations = 6;
  double max_time_ms = 0;
  int threads = 1;
};

struct SlamSolveSummary {
  double initial_cost = 0, final_cost = 0;
  int iterations = 0;
  bool usable = false;
  double ms = 0;
  std::string solver;
  BackendKind backend = BackendKind::kCpu;
};

class SlamSolver {
 public:
  // kUnavailable when the solver is not built into this library.
  static Expected<SlamSolver> Create(const Context& ctx, const SlamSolverOptions& o);
  Expected<SlamSolveSummary> Solve(const RefineProblem& p, RefineState* state) const;
  const SlamSolverOptions& options() const { return o_; }

 private:
  SlamSolver(Context ctx, SlamSolverOptions o) : ctx_(std::move(ctx)), o_(o) {}
  Context ctx_;
  SlamSolverOptions o_;
};

}  // namespace nrslam::slam
