// Internal: the graph-refinement energy (refine_problem.hpp) solved with Ceres on the CPU.
#pragma once

#include <string>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "slam/refine_problem.hpp"

namespace nrslam::slam {

enum class CeresLinearSolver { kCgnr, kEigenSparse, kSuiteSparse };

struct CeresRefineOptions {
  CeresLinearSolver linear_solver = CeresLinearSolver::kCgnr;
  int max_iterations = 6;
  double max_time_s = 0;  // 0 = none
  int threads = 1;
};

struct CeresRefineSummary {
  double initial_cost = 0, final_cost = 0;  // 1/2 E, as EvaluateCost
  int iterations = 0;
  double ms = 0;
  bool usable = false;                      // Ceres says the solution is usable
  std::string report;                       // Ceres' brief report
};

// Checks the problem (node indices in range, finite data, positive weights; errors name the edge)
// and minimises it from *state, which receives the result.
NRSLAM_EXPORT Status ValidateRefineProblem(const RefineProblem& p, const RefineState& s);
NRSLAM_EXPORT Expected<CeresRefineSummary> SolveCeres(const RefineProblem& p, const CeresRefineOptions& o, RefineState* state);

}  // namespace nrslam::slam
