// Internal: CUDA error handling for the CUDA backend (.cu files only).
#pragma once

#include <cuda_runtime.h>

#include <string>

#include "nrslam/core/status.hpp"

namespace nrslam::backends::cuda {

inline Status CudaStatus(cudaError_t e, const char* expr, const char* file, int line) {
  if (e == cudaSuccess) return Status::Ok();
  return Status(e == cudaErrorMemoryAllocation ? StatusCode::kOutOfMemory : StatusCode::kCudaError,
                std::string(expr) + " failed: " + cudaGetErrorName(e) + " (" + cudaGetErrorString(e) + ") at " + file +
                    ":" + std::to_string(line));
}

}  // namespace nrslam::backends::cuda

#define NRSLAM_CUDA_RETURN_IF_ERROR(expr)                                                      \
  do {                                                                                         \
    cudaError_t nrslam_cuda_err_ = (expr);                                                     \
    if (nrslam_cuda_err_ != cudaSuccess)                                                       \
      return ::nrslam::backends::cuda::CudaStatus(nrslam_cuda_err_, #expr, __FILE__, __LINE__); \
  } while (0)

#define NRSLAM_CUDA_CHECK_LAUNCH() NRSLAM_CUDA_RETURN_IF_ERROR(cudaGetLastError())
