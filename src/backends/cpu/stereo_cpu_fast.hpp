// Internal: the fast CPU stereo kernel (4 paths, 8-bit path costs, no full-size volumes) and its
// run-time instruction-set dispatch. Same results as the reference kernel in stereo_cpu.cpp, bit
// for bit (tests/stereo/test_stereo_fast.cpp).
#pragma once

#include <cstdint>
#include <string_view>

#include "backends/stereo_ops.hpp"
#include "nrslam/export.hpp"

namespace nrslam::backends::cpu {

// Kernel levels; kReference is the 16-bit cost-volume kernel of stereo_cpu.cpp.
enum class StereoCpuKernel { kReference = -1, kGeneric = 0, kAvx2 = 1, kAvx512 = 2 };

// The kernel that ComputeStereo runs for these parameters now: the fast kernel when num_paths
// is 4 and p1 + p2 + 62 < 255, at the best level this CPU supports, unless the environment
// variable NRSLAM_STEREO_CPU_KERNEL = reference | generic | avx2 | avx512 asks for another (a
// level the CPU lacks falls back to the best one below it). Exported for the tests.
NRSLAM_EXPORT StereoCpuKernel SelectStereoCpuKernel(const kernels::StereoParams& p, int num_paths);
NRSLAM_EXPORT std::string_view ToString(StereoCpuKernel k);
// Whether this CPU can run the level (kReference and kGeneric: always).
NRSLAM_EXPORT bool StereoCpuKernelSupported(StereoCpuKernel k);

Status ComputeStereoFast(const Context& ctx, const kernels::StereoParams& p, const StereoFrame& f,
                         StereoWorkspace* ws, StereoCpuKernel level);

// Flags of one row (saturation, texture gate), shared with the reference kernel.
void StereoFlagsRow(const std::uint8_t* c, const std::uint8_t* r, int pitch, int width, int saturation,
                    int texture_min_sum, int* colsum, std::uint8_t* out);

}  // namespace nrslam::backends::cpu
