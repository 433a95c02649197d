// CPU (TBB) backend of the Gauss-Newton / PCG refinement solver (refine_cpu_solver.hpp): the
// chunks of each pass run as TBB tasks inside the context's arena.
#include <tbb/parallel_for.h>

#include "backends/cpu/refine_cpu_solver.hpp"
#include "backends/refine_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cpu {
namespace {
struct TbbRunner {
  template <typename F>
  void operator()(int chunks, F&& f) const {
    tbb::parallel_for(
        tbb::blocked_range<int>(0, chunks, 1),
        [&](const tbb::blocked_range<int>& r) {
          for (int c = r.begin(); c < r.end(); ++c) f(c);
        },
        tbb::simple_partitioner());
  }
};
}  // namespace

Status SolveRefine(const Context& ctx, const slam::RefineProblem& p, const RefineLayout& layout,
                   const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary) {
  Status s;
  const TbbRunner run;
  std::unique_ptr<NodeCholesky> chol;
  if (o.linear_solver == slam::GnLinearSolver::kCholesky) chol = MakeNodeCholesky();
  ctx.impl().Run([&] { s = SolveRefineWith(run, ctx.num_threads(), p, layout, o, state, summary, chol.get()); });
  return s;
}

}  // namespace nrslam::backends::cpu
