// Internal: the host speckle filter of the CPU stereo backend. Invalidates the 4-connected
// regions of linked valid pixels (kernels::SpeckleLinked: neighbours within `range` px) that
// have fewer than `window` pixels: disparity NaN, confidence 0, valid 0.
//
// The regions are the connected components of a symmetric relation on the valid pixels of the
// input, so the result does not depend on the order in which they are found: here a union-find
// over horizontal runs of linked pixels (strips of rows in parallel, then their borders), which
// gives exactly the result of one flood fill over the whole image.
#pragma once

#include <cstdint>
#include <vector>

#include "nrslam/export.hpp"

namespace nrslam {
class Context;
namespace detail {

// Work buffers kept between frames (fresh allocations cost page faults every frame).
struct SpeckleWorkspace {
  // A horizontal run [x0, x1) of row y; union-find parent (run index) and, at a root, the
  // number of pixels of its set.
  struct Run {
    std::int32_t y, x0, x1, parent, size;
  };
  struct Strip {
    int r0 = 0, r1 = 0;                 // rows [r0, r1)
    std::vector<Run> runs;              // row by row
    std::vector<std::int32_t> row_begin;  // first run of each row, and the end
    std::vector<std::uint8_t> links;    // horizontal and vertical link masks of one row
  };
  std::vector<Strip> strips;
  std::vector<Run> all;
};

// `strips` <= 0: one strip per thread of the context's arena (at most one per 16 rows); else that
// many strips (at most one per row).
NRSLAM_EXPORT void SpeckleFilter(const Context& ctx, float* disp, float* conf, std::uint8_t* valid, int w, int h, int window,
                   float range, SpeckleWorkspace* ws, int strips = 0);

}  // namespace detail
}  // namespace nrslam
