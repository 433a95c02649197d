// Internal (CUDA only): nrslam's stream-ordered device memory pool.
//
// Every per-call device allocation of the CUDA backend (cudaMallocAsync / cudaFreeAsync pairs
// around a kernel sequence) goes through PoolMallocAsync. The CUDA runtime's default pool has a
// release threshold of 0: at every stream or device synchronisation it hands its unused memory
// back to the driver, so the next call maps fresh physical pages (tens of microseconds at the
// sizes of one SLAM frame). nrslam owns one pool per device instead, whose release threshold is
// ContextOptions::cuda_pool_keep_mb (default 256 MiB): up to that much stays mapped between calls.
// The application's own use of the default pool is left untouched. With a keep size of 0 no pool
// is created and allocations come from the default pool as before (the measured baseline).
// Memory is freed with cudaFreeAsync as usual; pools live until the process ends.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>

namespace nrslam::backends::cuda {

// The keep size is set by ConfigureDevicePool (backend_ops.hpp), which Context::Create calls.
// cudaMallocAsync on the current device, from nrslam's pool when one is configured for it.
cudaError_t PoolMallocAsync(void** ptr, std::size_t bytes, cudaStream_t stream);

template <typename T>
cudaError_t PoolMallocAsync(T** ptr, std::size_t bytes, cudaStream_t stream) {
  return PoolMallocAsync(reinterpret_cast<void**>(ptr), bytes, stream);
}

}  // namespace nrslam::backends::cuda
