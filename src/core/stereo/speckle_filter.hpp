// Internal: the speckle filter of the CPU backend. 4-connected regions of valid pixels whose
// neighbours' disparities are kernels::SpeckleLinked are found by union-find, in horizontal
// strips on the context's threads and then across the strip borders; regions smaller than
// `window` pixels become invalid (disparity NaN, confidence 0, valid 0). The regions are the
// connected components of a symmetric relation, so the result does not depend on the order of
// the unions (nor on the thread count), and equals the CUDA backend's.
#pragma once

#include <cstdint>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/export.hpp"

namespace nrslam::stereo {

struct SpeckleWork {  // kept by the caller between frames
  std::vector<std::int32_t> parent, size;
};

// Exported for the tests only. An empty ctx runs on the calling thread.
NRSLAM_EXPORT void SpeckleFilter(const Context& ctx, float* disp, float* conf, std::uint8_t* valid, int w, int h,
                                 int window, float range, SpeckleWork* work);

}  // namespace nrslam::stereo
