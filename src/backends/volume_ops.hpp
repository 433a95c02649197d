// Internal: per-backend entry points of the TSDF volume. Pointers are in the memory of the
// context's backend (host for cpu::, device for cuda::).
#pragma once

#include <cstddef>
#include <cstdint>

#include "kernels/tsdf_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::backends {

struct IntegrateResult {
  std::size_t updated = 0;
  std::size_t fresh = 0;
};

// Marching cubes in two phases so that the caller can size the outputs.
struct McCounts {
  std::size_t vertices = 0;
  std::size_t triangles = 0;
};
// Scratch of a marching-cubes run (backend memory): per edge slot a vertex id, per cell a triangle
// offset. Filled by McCount, read by McEmit.
struct McScratch {
  std::uint32_t* edge_ids = nullptr;  // 3 * num_voxels (+1 for the total)
  std::uint32_t* cell_offsets = nullptr;  // num_voxels (+1)
  void* temp = nullptr;                   // CUDA scan temp storage
  std::size_t temp_bytes = 0;
};
struct McOutputs {
  Float3* positions = nullptr;
  Float3* normals = nullptr;
  Float3* colors = nullptr;
  float* channels = nullptr;  // channel-major, num_vertices per channel
  std::int32_t* triangles = nullptr;  // 3 per triangle
};

namespace cpu {
Status Integrate(const Context& ctx, const kernels::IntegrateArgs& a, IntegrateResult* r);
Status McCount(const Context& ctx, const kernels::McArgs& a, const McScratch& s, McCounts* c);
Status McEmit(const Context& ctx, const kernels::McArgs& a, const McScratch& s, const McCounts& c, const McOutputs& o);
Status FillVolume(const Context& ctx, const kernels::VolumeData& v, bool tsdf_weight_color, int channel, float value,
                  bool observed_only);
Status VoxelCentres(const Context& ctx, const kernels::VolumeGrid& g, Float3* out);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
Status Integrate(const Context& ctx, const kernels::IntegrateArgs& a, IntegrateResult* r);
// Bytes of scan temp storage McCount needs for a volume of n voxels.
Status McTempBytes(std::size_t num_voxels, std::size_t* bytes);
Status McCount(const Context& ctx, const kernels::McArgs& a, const McScratch& s, McCounts* c);
Status McEmit(const Context& ctx, const kernels::McArgs& a, const McScratch& s, const McCounts& c, const McOutputs& o);
Status FillVolume(const Context& ctx, const kernels::VolumeData& v, bool tsdf_weight_color, int channel, float value,
                  bool observed_only);
Status VoxelCentres(const Context& ctx, const kernels::VolumeGrid& g, Float3* out);
}  // namespace cuda
#endif

}  // namespace nrslam::backends
