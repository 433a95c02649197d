// Internal: backend entry points of the stereo matcher. One call computes the disparity,
// validity and confidence of a frame. The CPU backend returns them before the speckle filter
// (the front end filters on the host); the CUDA backend runs the speckle filter on the device.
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
  Buffer<std::uint16_t> aggregated;  // h x w x dstride (CPU only)
  Buffer<std::int16_t> right_disp; // h x w, disparity index of the right view, -1 = none (CPU only)
  Buffer<std::uint8_t> path_costs; // CUDA only: one h x w x dstride volume per path, 8 or 16 bits
  Buffer<std::int32_t> labels;     // CUDA only: speckle regions (union-find), h x w
  Buffer<std::int32_t> region_size;
  Buffer<float> disparity;         // h x w, NaN = invalid
  Buffer<float> confidence;        // h x w
  Buffer<std::uint8_t> valid;      // h x w, 255 / 0
  std::shared_ptr<void> cpu_fast;  // buffers of the fast CPU kernel (backends/cpu/stereo_cpu_fast.cpp)
};

// Host-side inputs and outputs. The CPU backend reads padded grey images (see
// stereo_kernels.hpp), the CUDA backend dense grey images (width x height, page-locked when the
// front end could have it); outputs land in host memory.
struct StereoFrame {
  const std::uint8_t* left_padded = nullptr;
  const std::uint8_t* right_padded = nullptr;
  const std::uint8_t* left_grey = nullptr;
  const std::uint8_t* right_grey = nullptr;
  float* out_disparity = nullptr;
  float* out_confidence = nullptr;
  std::uint8_t* out_valid = nullptr;
};

// The speckle filter: 4-connected regions of kernels::SpeckleLinked disparities smaller than
// `window` pixels become invalid; window 0 = off.
struct SpeckleParams {
  int window = 0;
  float range = 2.0f;
};

namespace cpu {
Status ComputeStereo(const Context& ctx, const kernels::StereoParams& p, int num_paths, const StereoFrame& f,
                     StereoWorkspace* ws);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
// Includes the speckle filter.
Status ComputeStereo(const Context& ctx, const kernels::StereoParams& p, int num_paths, const SpeckleParams& speckle,
                     const StereoFrame& f, StereoWorkspace* ws);
}  // namespace cuda
#endif

}  // namespace nrslam::backends
