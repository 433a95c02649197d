// Internal: backend entry points of the template map (planar TSDF + multi-band blending).
// Pointers are in the memory of the context's backend. See src/core/kernels/mosaic_kernels.hpp.
#pragma once

#include <cstddef>
#include <cstdint>

#include "kernels/mosaic_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::backends {

struct MosaicCounts {
  std::size_t projected = 0, merged = 0, conflicts = 0, added = 0, color_updated = 0;
};

#define NRSLAM_MOSAIC_OPS                                                                                  \
  Status MosaicPrep(const Context& ctx, const kernels::PrepArgs& a);                                      \
  Status MosaicBlur3(const Context& ctx, const kernels::BlurKernel& k, const Float3* in, Float3* tmp,      \
                     Float3* out, int w, int h);                                                           \
  Status MosaicBlur1(const Context& ctx, const kernels::BlurKernel& k, const float* in, float* tmp,        \
                     float* out, int w, int h);                                                            \
  Status MosaicSplitBands(const Context& ctx, const Float3* img, Float3* l0, Float3* l1, Float3* b0,      \
                          std::size_t n);                                                                  \
  /* Clears the z-buffer, projects every point, fills zbuf; counts->projected. */                          \
  Status MosaicProject(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts);        \
  /* Classifies pixels, writes state / wmax and the exclusive scan of new-point flags; */                  \
  /* counts->merged, conflicts, added (new pixels). */                                                     \
  Status MosaicClassify(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts);       \
  Status MosaicMerge(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts);          \
  Status MosaicNewPoints(const Context& ctx, const kernels::IntegrateArgs& a);                            \
  Status MosaicFixedPoint(const Context& ctx, const Float3* xw, const Float3* warped, Float3* x0,         \
                          std::size_t n);                                                                  \
  Status MosaicRender(const Context& ctx, const kernels::RenderArgs& a);

namespace cpu {
NRSLAM_MOSAIC_OPS
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
NRSLAM_MOSAIC_OPS
}  // namespace cuda
#endif

#undef NRSLAM_MOSAIC_OPS

}  // namespace nrslam::backends
