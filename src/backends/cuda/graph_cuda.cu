// CUDA backend of the deformation graph: the shared element functions as kernels on the
// context's stream. Plain structs only (no Eigen in device code).
#include <cuda_runtime.h>

#include "backends/backend_ops.hpp"
#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"
#include "context_impl.hpp"

namespace nrslam::backends::cuda {
namespace {

constexpr int kBlock = 256;

unsigned Blocks(std::size_t n) { return static_cast<unsigned>((n + kBlock - 1) / kBlock); }

struct SkinningCounters {
  unsigned long long unbound;
  unsigned long long first_bad;
  unsigned long long recomputed;
  unsigned long long unbound_before;
};

__global__ void SkinningKernel(SkinningArgs a, SkinningCounters* counters) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  std::int32_t ids[kernels::kMaxK + 1];
  float d2[kernels::kMaxK + 1];
  const Float3 p = a.points[i];
  std::int32_t* oi = a.out_ids + i * a.k;
  float* ow = a.out_w + i * a.k;
  const bool finite = kernels::IsFinite(p.x) && kernels::IsFinite(p.y) && kernels::IsFinite(p.z);
  if (a.filter.marked != nullptr) {
    if (finite && !kernels::CellMarked(a.filter, p)) return;
    atomicAdd(&counters->recomputed, 1ull);
    if (oi[0] < 0) atomicAdd(&counters->unbound_before, 1ull);
  }
  if (!finite) {
    atomicMin(&counters->first_bad, static_cast<unsigned long long>(i));
    kernels::SkinningWeights(0, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
    return;
  }
  const int c = kernels::KnnQuery(a.grid, p, a.continuous ? a.k + 1 : a.k, a.max_d2, -1, ids, d2);
  if (c == 0) atomicAdd(&counters->unbound, 1ull);
  kernels::SkinningWeights(c, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
}

// Fixed-K warp: vectorised loads of the K indices and weights of a point.
template <int K>
__global__ void WarpDisplacementKernelK(const Float3* __restrict__ points, const int4* __restrict__ ids,
                                        const float4* __restrict__ w, const Float3* __restrict__ disp,
                                        Float3* __restrict__ out, std::size_t n) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  constexpr int V = K / 4;
  const Float3 p = points[i];
  float x = p.x, y = p.y, z = p.z;
#pragma unroll
  for (int v = 0; v < V; ++v) {
    const int4 id = __ldg(ids + i * V + v);
    const float4 ww = __ldg(w + i * V + v);
    const int idv[4] = {id.x, id.y, id.z, id.w};
    const float wv[4] = {ww.x, ww.y, ww.z, ww.w};
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      if (idv[j] < 0) continue;
      const Float3 d = disp[idv[j]];
      x += wv[j] * d.x;
      y += wv[j] * d.y;
      z += wv[j] * d.z;
    }
  }
  out[i] = {x, y, z};
}

__global__ void WarpDisplacementKernel(WarpArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  a.out_points[i] = kernels::WarpByDisplacement(a.points[i], a.ids + i * a.k, a.w + i * a.k, a.k, a.displacements);
}

__global__ void WarpDualQuaternionKernel(WarpArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  // Two calls rather than a pointer to a local for the normal-less case: nvcc 13 (-O3) dropped the
  // normal path of the inlined warp when its output could be a local (a `Float3 dummy`), so the
  // normals were never written (found by the CPU-vs-CUDA test on an H100).
  if (a.normals != nullptr && a.out_normals != nullptr) {
    kernels::WarpByDualQuaternions(a.points[i], a.normals + i, a.ids + i * a.k, a.w + i * a.k, a.k, a.transforms,
                                   a.out_points + i, a.out_normals + i);
  } else {
    kernels::WarpByDualQuaternions(a.points[i], nullptr, a.ids + i * a.k, a.w + i * a.k, a.k, a.transforms,
                                   a.out_points + i, nullptr);
  }
}

cudaStream_t StreamOf(const Context& ctx) { return static_cast<cudaStream_t>(ctx.impl().stream); }

}  // namespace

Status ComputeSkinning(const Context& ctx, const SkinningArgs& a, SkinningResult* r) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  SkinningCounters* dc = nullptr;
  NRSLAM_CUDA_RETURN_IF_ERROR(PoolMallocAsync(reinterpret_cast<void**>(&dc), sizeof(SkinningCounters), s));
  const SkinningCounters init{0ull, ~0ull, 0ull, 0ull};
  cudaError_t e = cudaMemcpyAsync(dc, &init, sizeof(init), cudaMemcpyHostToDevice, s);
  if (e == cudaSuccess) {
    SkinningKernel<<<Blocks(a.num_points), kBlock, 0, s>>>(a, dc);
    e = cudaGetLastError();
  }
  SkinningCounters host{};
  if (e == cudaSuccess) e = cudaMemcpyAsync(&host, dc, sizeof(host), cudaMemcpyDeviceToHost, s);
  cudaFreeAsync(dc, s);
  if (e == cudaSuccess) e = cudaStreamSynchronize(s);
  NRSLAM_CUDA_RETURN_IF_ERROR(e);
  r->num_unbound = static_cast<std::size_t>(host.unbound);
  r->first_nonfinite = host.first_bad == ~0ull ? -1 : static_cast<std::int64_t>(host.first_bad);
  r->num_recomputed = a.filter.marked != nullptr ? static_cast<std::size_t>(host.recomputed) : a.num_points;
  r->num_unbound_before = static_cast<std::size_t>(host.unbound_before);
  return Status::Ok();
}

Status WarpPoints(const Context& ctx, const WarpArgs& a) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  if (a.k == 8) {
    WarpDisplacementKernelK<8><<<Blocks(a.num_points), kBlock, 0, s>>>(
        a.points, reinterpret_cast<const int4*>(a.ids), reinterpret_cast<const float4*>(a.w), a.displacements,
        a.out_points, a.num_points);
  } else if (a.k == 4) {
    WarpDisplacementKernelK<4><<<Blocks(a.num_points), kBlock, 0, s>>>(
        a.points, reinterpret_cast<const int4*>(a.ids), reinterpret_cast<const float4*>(a.w), a.displacements,
        a.out_points, a.num_points);
  } else {
    WarpDisplacementKernel<<<Blocks(a.num_points), kBlock, 0, s>>>(a);
  }
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status WarpDualQuaternion(const Context& ctx, const WarpArgs& a) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  WarpDualQuaternionKernel<<<Blocks(a.num_points), kBlock, 0, StreamOf(ctx)>>>(a);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
