// CUDA backend of the Gauss-Newton / PCG refinement solver: the Context wrapper of the persistent
// solve kernel (refine_cuda_kernel.cuh).
#include <cuda_runtime.h>

#include <cstdio>
#include <cstdlib>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/refine_cuda_kernel.cuh"
#include "backends/refine_ops.hpp"
#include "context_impl.hpp"
#include "env_flag.hpp"

namespace nrslam::backends::cuda {

Status SolveRefine(const Context& ctx, const slam::RefineProblem& p, const RefineLayout& layout,
                   const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  // NRSLAM_REFINE_PROFILE=1: the kernel's time and thread 0's clock per phase, to stderr per call.
  static const bool profile = detail::EnvFlag("NRSLAM_REFINE_PROFILE");
  // NRSLAM_REFINE_CUDA_THREADS=256|512|1024: the solve block's size (default 512).
  static const int threads = [] {
    const char* v = std::getenv("NRSLAM_REFINE_CUDA_THREADS");
    const int t = v ? std::atoi(v) : 0;
    return t == 256 || t == 512 || t == 1024 ? t : refine_detail::kDefaultThreads;
  }();
  // NRSLAM_REFINE_CUDA_TPN=1|2|4: at most this many threads per node in the node product (default 4).
  static const int tpn_limit = [] {
    const char* v = std::getenv("NRSLAM_REFINE_CUDA_TPN");
    const int t = v ? std::atoi(v) : 0;
    return t == 1 || t == 2 || t == 4 ? t : 4;
  }();
  float kernel_ms = 0;
  long long cycles[refine_detail::kPhases] = {};
  NRSLAM_CUDA_RETURN_IF_ERROR(refine_detail::RunRefineSolve(static_cast<cudaStream_t>(ctx.impl().stream), p,
                                                            layout, o, state, summary, profile ? &kernel_ms : nullptr,
                                                            true, profile ? cycles : nullptr, threads, tpn_limit));
  if (profile) {
    int khz = 0;
    cudaDeviceGetAttribute(&khz, cudaDevAttrClockRate, ctx.cuda_device());
    const double us = khz > 0 ? 1e3 / khz : 0;  // microseconds per cycle
    std::fprintf(stderr,
                 "refine cuda profile (nodes %d, matches %zu, %d threads): kernel %.3f ms, %d iterations, %d PCG; thread 0 us: "
                 "linearise %.1f, setup %.1f, match product %.1f, node product %.1f, update %.1f, step %.1f\n",
                 p.num_nodes, p.matches.size(), threads, kernel_ms, summary->iterations, summary->pcg_iterations_total,
                 cycles[0] * us, cycles[1] * us, cycles[2] * us, cycles[3] * us, cycles[4] * us, cycles[5] * us);
  }
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
