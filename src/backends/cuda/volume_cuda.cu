// CUDA backend of the TSDF volume: the shared element functions as kernels on the context's
// stream; scans with CUB. Plain structs only (no Eigen in device code).
#include <cub/device/device_scan.cuh>
#include <cuda_runtime.h>

#include <mutex>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"
#include "backends/volume_ops.hpp"
#include "context_impl.hpp"
#include "kernels/mc_table.hpp"

namespace nrslam::backends::cuda {
namespace {

constexpr int kBlock = 256;

unsigned Blocks(std::size_t n) { return static_cast<unsigned>((n + kBlock - 1) / kBlock); }
cudaStream_t StreamOf(const Context& ctx) { return static_cast<cudaStream_t>(ctx.impl().stream); }

__constant__ kernels::McTable c_table;

// The case table goes to constant memory once per device.
Status EnsureTable(int device) {
  static std::mutex m;
  static bool done[64] = {};
  std::lock_guard<std::mutex> lock(m);
  if (device < 0 || device >= 64) return InvalidArgument("CUDA device id out of range");
  if (done[device]) return Status::Ok();
  const kernels::McTable& t = kernels::MarchingCubesTable();
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyToSymbol(c_table, &t, sizeof(t)));
  done[device] = true;
  return Status::Ok();
}

struct Counters {
  unsigned long long updated;
  unsigned long long fresh;
};

__global__ void IntegrateKernel(kernels::IntegrateArgs a, Counters* counters) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  int k = 0;
  if (i < a.vol.num_voxels) k = kernels::IntegrateVoxel(a, i);
  // Warp-aggregated counts.
  const unsigned upd = __ballot_sync(0xffffffffu, k > 0);
  const unsigned fr = __ballot_sync(0xffffffffu, k == 2);
  if ((threadIdx.x & 31) == 0) {
    if (upd) atomicAdd(&counters->updated, static_cast<unsigned long long>(__popc(upd)));
    if (fr) atomicAdd(&counters->fresh, static_cast<unsigned long long>(__popc(fr)));
  }
}

__global__ void McFlagKernel(kernels::McArgs a, std::uint32_t* edge_ids, std::uint32_t* cell_counts) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_voxels) return;
  int x, y, z;
  kernels::VoxelCoords(a.grid, i, &x, &y, &z);
  for (int axis = 0; axis < 3; ++axis) edge_ids[3 * i + axis] = kernels::McEdgeHasVertex(a, x, y, z, axis) ? 1u : 0u;
  const int cube = kernels::McCellCase(a, x, y, z);
  cell_counts[i] = cube < 0 ? 0u : static_cast<std::uint32_t>(c_table.count[cube]);
}

__global__ void McVertexKernel(kernels::McArgs a, const std::uint32_t* edge_ids, McOutputs o, std::size_t nv) {
  const std::size_t k = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (k >= 3 * a.num_voxels) return;
  if (edge_ids[k + 1] == edge_ids[k]) return;
  const std::size_t i = k / 3;
  const int axis = static_cast<int>(k - 3 * i);
  int x, y, z;
  kernels::VoxelCoords(a.grid, i, &x, &y, &z);
  const std::uint32_t v = edge_ids[k];
  kernels::McEdgeVertex(a, x, y, z, axis, o.positions + v, o.normals + v, o.colors + v,
                        o.channels != nullptr ? o.channels + v : nullptr, nv);
}

__global__ void McTriangleKernel(kernels::McArgs a, const std::uint32_t* edge_ids, const std::uint32_t* cell_offsets,
                                 std::int32_t* tris) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_voxels) return;
  const std::uint32_t t0 = cell_offsets[i];
  const std::uint32_t nt = cell_offsets[i + 1] - t0;
  if (nt == 0) return;
  int x, y, z;
  kernels::VoxelCoords(a.grid, i, &x, &y, &z);
  const int cube = kernels::McCellCase(a, x, y, z);
  for (std::uint32_t t = 0; t < nt; ++t)
    for (int k = 0; k < 3; ++k) {
      const int e = c_table.edges[cube][3 * t + k];
      tris[3 * (t0 + t) + k] = static_cast<std::int32_t>(edge_ids[kernels::McEdgeSlot(a.grid, x, y, z, e)]);
    }
}

__global__ void FillKernel(kernels::VolumeData v, bool reset, int channel, float value, bool observed_only) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_voxels) return;
  if (reset) {
    v.tsdf[i] = 1.0f;
    v.weight[i] = 0.0f;
    v.color[i] = Float3{};
    for (int c = 0; c < v.num_channels; ++c) v.channels[static_cast<std::size_t>(c) * v.num_voxels + i] = 0.0f;
  } else if (!observed_only || v.weight[i] > 0.0f) {
    v.channels[static_cast<std::size_t>(channel) * v.num_voxels + i] = value;
  }
}

__global__ void CentresKernel(kernels::VolumeGrid g, Float3* out, std::size_t n) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  int x, y, z;
  kernels::VoxelCoords(g, i, &x, &y, &z);
  out[i] = kernels::VoxelCentre(g, x, y, z);
}

}  // namespace

Status Integrate(const Context& ctx, const kernels::IntegrateArgs& a, IntegrateResult* r) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Counters* dc = nullptr;
  NRSLAM_CUDA_RETURN_IF_ERROR(PoolMallocAsync(reinterpret_cast<void**>(&dc), sizeof(Counters), s));
  cudaError_t e = cudaMemsetAsync(dc, 0, sizeof(Counters), s);
  if (e == cudaSuccess) {
    IntegrateKernel<<<Blocks(a.vol.num_voxels), kBlock, 0, s>>>(a, dc);
    e = cudaGetLastError();
  }
  Counters host{};
  if (e == cudaSuccess) e = cudaMemcpyAsync(&host, dc, sizeof(host), cudaMemcpyDeviceToHost, s);
  cudaFreeAsync(dc, s);
  if (e == cudaSuccess) e = cudaStreamSynchronize(s);
  NRSLAM_CUDA_RETURN_IF_ERROR(e);
  r->updated = static_cast<std::size_t>(host.updated);
  r->fresh = static_cast<std::size_t>(host.fresh);
  return Status::Ok();
}

Status McTempBytes(std::size_t num_voxels, std::size_t* bytes) {
  std::size_t b = 0;
  NRSLAM_CUDA_RETURN_IF_ERROR(CUB_NS_QUALIFIER::DeviceScan::ExclusiveSum(nullptr, b, static_cast<std::uint32_t*>(nullptr),
                                                            static_cast<std::uint32_t*>(nullptr),
                                                            static_cast<int>(3 * num_voxels + 1)));
  *bytes = b;
  return Status::Ok();
}

Status McCount(const Context& ctx, const kernels::McArgs& a, const McScratch& sc, McCounts* c) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  NRSLAM_RETURN_IF_ERROR(EnsureTable(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t n = a.num_voxels;
  // Set the trailing entries to 0 so that an exclusive scan over n+1 values leaves the total there.
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(sc.edge_ids + 3 * n, 0, sizeof(std::uint32_t), s));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(sc.cell_offsets + n, 0, sizeof(std::uint32_t), s));
  McFlagKernel<<<Blocks(n), kBlock, 0, s>>>(a, sc.edge_ids, sc.cell_offsets);
  NRSLAM_CUDA_CHECK_LAUNCH();
  std::size_t temp = sc.temp_bytes;
  NRSLAM_CUDA_RETURN_IF_ERROR(
      CUB_NS_QUALIFIER::DeviceScan::ExclusiveSum(sc.temp, temp, sc.edge_ids, sc.edge_ids, static_cast<int>(3 * n + 1), s));
  temp = sc.temp_bytes;
  NRSLAM_CUDA_RETURN_IF_ERROR(
      CUB_NS_QUALIFIER::DeviceScan::ExclusiveSum(sc.temp, temp, sc.cell_offsets, sc.cell_offsets, static_cast<int>(n + 1), s));
  std::uint32_t totals[2] = {0, 0};
  NRSLAM_CUDA_RETURN_IF_ERROR(
      cudaMemcpyAsync(&totals[0], sc.edge_ids + 3 * n, sizeof(std::uint32_t), cudaMemcpyDeviceToHost, s));
  NRSLAM_CUDA_RETURN_IF_ERROR(
      cudaMemcpyAsync(&totals[1], sc.cell_offsets + n, sizeof(std::uint32_t), cudaMemcpyDeviceToHost, s));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(s));
  c->vertices = totals[0];
  c->triangles = totals[1];
  return Status::Ok();
}

Status McEmit(const Context& ctx, const kernels::McArgs& a, const McScratch& sc, const McCounts& c, const McOutputs& o) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  McVertexKernel<<<Blocks(3 * a.num_voxels), kBlock, 0, s>>>(a, sc.edge_ids, o, c.vertices);
  NRSLAM_CUDA_CHECK_LAUNCH();
  McTriangleKernel<<<Blocks(a.num_voxels), kBlock, 0, s>>>(a, sc.edge_ids, sc.cell_offsets, o.triangles);
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(s));
  return Status::Ok();
}

Status FillVolume(const Context& ctx, const kernels::VolumeData& v, bool reset, int channel, float value,
                  bool observed_only) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  FillKernel<<<Blocks(v.num_voxels), kBlock, 0, StreamOf(ctx)>>>(v, reset, channel, value, observed_only);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status VoxelCentres(const Context& ctx, const kernels::VolumeGrid& g, Float3* out) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  const std::size_t n = static_cast<std::size_t>(g.nx) * g.ny * g.nz;
  CentresKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(g, out, n);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
