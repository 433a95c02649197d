// Internal: the per-backend entry points that src/core dispatches to. One coarse call per stage.
// Pointers are in the memory of the context's backend (host for cpu::, device for cuda::).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "kernels/graph_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::backends {

struct SkinningArgs {
  kernels::NodeGridView grid;
  const Float3* points = nullptr;
  std::size_t num_points = 0;
  int k = 0;
  float max_d2 = 0;
  float inv_two_sigma2 = 0;
  float min_weight = 0;
  bool continuous = true;
  std::int32_t* out_ids = nullptr;
  float* out_w = nullptr;
  // When filter.marked is set, only points in marked cells are recomputed (in place; the others keep
  // their rows), and the counters below refer to the recomputed points.
  kernels::CellFilterView filter;
};
struct SkinningResult {
  std::size_t num_unbound = 0;
  std::size_t num_recomputed = 0;
  std::size_t num_unbound_before = 0;  // recomputed points that were unbound before (filtered mode)
  std::int64_t first_nonfinite = -1;  // index of the first non-finite point, -1 if none
};

struct WarpArgs {
  const Float3* points = nullptr;
  const Float3* normals = nullptr;  // may be null (dual-quaternion warp only)
  std::size_t num_points = 0;
  const std::int32_t* ids = nullptr;
  const float* w = nullptr;
  int k = 0;
  const Float3* displacements = nullptr;         // WarpPoints
  const DualQuaternion* transforms = nullptr;    // WarpDualQuaternion
  Float3* out_points = nullptr;
  Float3* out_normals = nullptr;
};

// DeformationGraph::InverseWarpOnHost: a.points are the world points (a.filter unused), a.out_ids /
// a.out_w get the final skinning, canonical the final points.
struct InverseWarpArgs {
  SkinningArgs skin;
  const Float3* displacements = nullptr;
  int iterations = 0;
  Float3* canonical = nullptr;
};

namespace cpu {
Status ComputeSkinning(const Context& ctx, const SkinningArgs& a, SkinningResult* r);
Status InverseWarp(const Context& ctx, const InverseWarpArgs& a, SkinningResult* r);
Status WarpPoints(const Context& ctx, const WarpArgs& a);
Status WarpDualQuaternion(const Context& ctx, const WarpArgs& a);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
// Runtime and memory.
int DeviceCount(std::string* why_none);
std::vector<CudaDeviceInfo> Devices(std::string* why_none);
Status CreateStream(int device, void** stream);
void DestroyStream(int device, void* stream) noexcept;
Status Synchronize(int device, void* stream);
Status Allocate(int device, std::size_t bytes, void** ptr);
void Free(int device, void* ptr) noexcept;
// Sets how much unused memory nrslam's stream-ordered pool of `device` keeps between calls
// (device_pool.cuh), creating the pool on first use; 0 = allocate from the runtime's default pool.
// The last call for a device wins.
Status ConfigureDevicePool(int device, std::size_t keep_bytes);
// Page-locked host memory (fast, asynchronous transfers); FreePinned ignores errors (it may run
// at process exit, after the runtime has gone).
Status AllocatePinned(std::size_t bytes, void** ptr);
void FreePinned(void* ptr) noexcept;
Status CopyHostToDevice(int device, void* stream, void* dst, const void* src, std::size_t bytes);
Status CopyDeviceToHost(int device, void* stream, void* dst, const void* src, std::size_t bytes);
Status CopyDeviceToDevice(int device, void* stream, void* dst, const void* src, std::size_t bytes);

// Deformation graph.
Status ComputeSkinning(const Context& ctx, const SkinningArgs& a, SkinningResult* r);
Status WarpPoints(const Context& ctx, const WarpArgs& a);
Status WarpDualQuaternion(const Context& ctx, const WarpArgs& a);
}  // namespace cuda
#endif

}  // namespace nrslam::backends
