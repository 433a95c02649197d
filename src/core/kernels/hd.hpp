// Host/device annotation for element functions shared by the CPU and CUDA backends.
// The bodies of NRSLAM_HD functions must not depend on __CUDACC__ (one definition for both).
#pragma once
#if defined(__CUDACC__)
#define NRSLAM_HD __host__ __device__ __forceinline__
#else
#define NRSLAM_HD inline
#endif

namespace nrslam::kernels {
NRSLAM_HD bool IsFinite(float v) { return v == v && v <= 3.4028234e38f && v >= -3.4028234e38f; }
}  // namespace nrslam::kernels
