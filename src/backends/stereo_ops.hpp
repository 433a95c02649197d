// Internal: backend entry points of the stereo matcher. One call computes the raw (pre-speckle)
// disparity, validity and confidence of a frame; the speckle filter runs on the host afterwards.
#pragma once

#include <cstdint>
#include <memory>

#include "kernels/stereo_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::backends {

// Work buffers in the memory of the context's backend; grown on demand, kept between frames.
struct StereoWorkspace {
  Buffer<std::uint8_t> left;       // padded grey, (h + 2 kPadY) x pitch
  Buffer<std::uint8_t> right;
  Buffer<std::uint64_t> census_left;   // h x w
  Buffer<std::uint64_t> census_right;
  Buffer<std::uint8_t> flags;      // h x w
  Buffer<std::uint8_t> cost;       // h x w x dstride (CPU only; CUDA computes costs on the fly)
  Buffer<std::uint16_t> aggregated;  // h x w x dstride
  Buffer<std::int16_t> right_disp; // h x w, disparity index of the right view, -1 = none
  Buffer<float> disparity;         // h x w, NaN = invalid
  Buffer<float> confidence;        // h x w
  Buffer<std::uint8_t> valid;      // h x w, 255 / 0
  std::shared_ptr<void> cpu_fast;  // buffers of the fast CPU kernel (backends/cpu/stereo_cpu_fast.cpp)
};

// Host-side inputs: padded grey images (see stereo_kernels.hpp). Outputs land in host memory.
struct StereoFrame {
  const std::uint8_t* left_padded = nullptr;
  const std::uint8_t* right_padded = nullptr;
  float* out_disparity = nullptr;
  float* out_confidence = nullptr;
  std::uint8_t* out_valid = nullptr;
};

namespace cpu {
Status ComputeStereo(const Context& ctx, const kernels::StereoParams& p, int num_paths, const StereoFrame& f,
                     StereoWorkspace* ws);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
Status ComputeStereo(const Context& ctx, const kernels::StereoParams& p, int num_paths, const StereoFrame& f,
                     StereoWorkspace* ws);
}  // namespace cuda
#endif

}  // namespace nrslam::backends
