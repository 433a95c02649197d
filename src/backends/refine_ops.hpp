// Internal: backend entry points of the graph-refinement solver (src/core/slam/gn_solver.hpp).
// The problem arrives validated (slam::ValidateRefine) together with its node-side adjacency,
// built once on the host; each backend runs the whole Levenberg-Marquardt solve in one call.
#pragma once

#include <cstdint>
#include <vector>

#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "backends/refine_layout.hpp"
#include "slam/gn_solver.hpp"
#include "slam/refine_problem.hpp"

namespace nrslam::backends {

namespace cpu {
Status SolveRefine(const Context& ctx, const slam::RefineProblem& p, const RefineLayout& layout,
                   const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
Status SolveRefine(const Context& ctx, const slam::RefineProblem& p, const RefineLayout& layout,
                   const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary);
}  // namespace cuda
#endif

}  // namespace nrslam::backends
