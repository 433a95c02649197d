// Internal: the host speckle filter of the CPU stereo backend. Invalidates the 4-connected
// regions of linked valid pixels (kernels::SpeckleLinked: neighbours within `range` px) that
// have fewer than `window` pixels: disparity NaN, confidence 0, valid 0.
//
// The regions are the connected components of a symmetric relation on the valid pixels of the
// input, so the result does not depend on the order in which they are found. Strips of rows are
// flood-filled in parallel (regions cut by a strip border are merged afterwards by a union-find
// over the pieces that touch a border), which gives exactly the result of one flood fill over the
// whole image.
#pragma once

#include <cstdint>
#include <vector>

#include "nrslam/export.hpp"

namespace nrslam {
class Context;
namespace detail {

// Work buffers kept between frames (fresh allocations cost page faults every frame).
struct SpeckleWorkspace {
  // One strip of rows [r0, r1) and the pieces of regions in it that touch a strip border.
  struct Strip {
    struct Piece {
      std::int32_t size;       // pixels in this strip
      std::int32_t mem_begin;  // first member in `deferred` (only when size < window), else -1
    };
    int r0 = 0, r1 = 0;
    std::vector<std::int32_t> stack, members, deferred;
    std::vector<Piece> pieces;
    std::vector<std::int32_t> piece_of;  // local label (1-based) -> piece index, -1 = none
  };
  std::vector<std::int32_t> label;
  std::vector<Strip> strips;
};

// `strips` <= 0: one strip per thread of the context's arena (at most one per 16 rows); else that
// many strips (at most one per row).
NRSLAM_EXPORT void SpeckleFilter(const Context& ctx, float* disp, float* conf, std::uint8_t* valid, int w, int h, int window,
                   float range, SpeckleWorkspace* ws, int strips = 0);

}  // namespace detail
}  // namespace nrslam
