// Internal: a cv::MatAllocator in page-locked host memory, for the host images that the CUDA
// backend uploads or downloads every frame (transfers run at full bus speed and asynchronously).
// Set `mat.allocator = PinnedMatAllocator()` on an empty Mat before create(); when pinned memory
// cannot be had (or the build has no CUDA) OpenCV falls back to its default allocator.
#pragma once

#include <opencv2/core.hpp>

namespace nrslam {

// nullptr when the build has no CUDA. The allocator lives until the process ends.
cv::MatAllocator* PinnedMatAllocator();

}  // namespace nrslam
