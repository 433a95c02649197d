// CUDA backend of the Gauss-Newton / PCG refinement solver: the Context wrapper of the persistent
// solve kernel (refine_cuda_kernel.cuh).
#include <cuda_runtime.h>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/refine_cuda_kernel.cuh"
#include "backends/refine_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cuda {

Status SolveRefine(const Context& ctx, const slam::RefineProblem& p, const RefineLayout& layout,
                   const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  NRSLAM_CUDA_RETURN_IF_ERROR(
      refine_detail::RunRefineSolve(static_cast<cudaStream_t>(ctx.impl().stream), p, layout, o, state, summary));
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
