// CUDA backend of the deformation graph: the shared element functions as kernels on the
// context's stream. Plain structs only (no Eigen in device code).
#include <cuda_runtime.h>

#include <cstring>
#include <vector>

#include "backends/backend_ops.hpp"
#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"
#include "backends/cuda/pinned_staging.cuh"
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

struct InverseWarpCounters {
  unsigned long long unbound;
  unsigned long long first_bad;
};

__global__ void InverseWarpKernel(SkinningArgs a, const Float3* disp, int iterations, Float3* canonical,
                                  InverseWarpCounters* counters) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  const Float3 y = a.points[i];
  std::int32_t* oi = a.out_ids + i * a.k;
  float* ow = a.out_w + i * a.k;
  if (!kernels::IsFinite(y.x) || !kernels::IsFinite(y.y) || !kernels::IsFinite(y.z)) {
    atomicMin(&counters->first_bad, static_cast<unsigned long long>(i));
    std::int32_t ids[kernels::kMaxK + 1];
    float d2[kernels::kMaxK + 1];
    kernels::SkinningWeights(0, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
    canonical[i] = y;
    return;
  }
  bool bound = true;
  canonical[i] = kernels::InverseWarpPoint(a.grid, y, a.k, a.max_d2, a.inv_two_sigma2, a.min_weight, a.continuous, disp,
                                           iterations, oi, ow, &bound);
  if (!bound) atomicAdd(&counters->unbound, 1ull);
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

Status InverseWarpStaged(const Context& ctx, const InverseWarpArgs& ia, std::size_t num_nodes, SkinningResult* r) {
  const SkinningArgs& h = ia.skin;
  const std::size_t n = h.num_points, k = static_cast<std::size_t>(h.k);
  if (n == 0) return Status::Ok();
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  auto align = [](std::size_t v) { return (v + 255) & ~std::size_t(255); };
  // [counters | points | displacements] up, [counters | canonical | ids | weights] down.
  const std::size_t o_cnt = 0, o_pts = align(sizeof(InverseWarpCounters)), o_disp = align(o_pts + n * sizeof(Float3));
  const std::size_t up_bytes = o_disp + num_nodes * sizeof(Float3);
  const std::size_t o_can = align(up_bytes), o_ids = align(o_can + n * sizeof(Float3));
  const std::size_t o_w = align(o_ids + n * k * sizeof(std::int32_t)), total = o_w + n * k * sizeof(float);
  std::vector<unsigned char> up_pageable, down_pageable;
  unsigned char* up = PinnedUploadStage().Get(up_bytes);
  if (up == nullptr) {
    up_pageable.resize(up_bytes);
    up = up_pageable.data();
  }
  const InverseWarpCounters init{0ull, ~0ull};
  std::memcpy(up + o_cnt, &init, sizeof(init));
  std::memcpy(up + o_pts, h.points, n * sizeof(Float3));
  if (num_nodes > 0) std::memcpy(up + o_disp, ia.displacements, num_nodes * sizeof(Float3));
  // The download spans the counters and the outputs (the inputs in between come along: one copy).
  const std::size_t down_bytes = total;
  unsigned char* down = PinnedDownloadStage().Get(down_bytes);
  if (down == nullptr) {
    down_pageable.resize(down_bytes);
    down = down_pageable.data();
  }
  unsigned char* dev = nullptr;
  NRSLAM_CUDA_RETURN_IF_ERROR(PoolMallocAsync(reinterpret_cast<void**>(&dev), total, s));
  cudaError_t e = cudaMemcpyAsync(dev, up, up_bytes, cudaMemcpyHostToDevice, s);
  if (e == cudaSuccess) {
    SkinningArgs d = h;
    d.points = reinterpret_cast<const Float3*>(dev + o_pts);
    d.out_ids = reinterpret_cast<std::int32_t*>(dev + o_ids);
    d.out_w = reinterpret_cast<float*>(dev + o_w);
    InverseWarpKernel<<<Blocks(n), kBlock, 0, s>>>(d, reinterpret_cast<const Float3*>(dev + o_disp), ia.iterations,
                                                   reinterpret_cast<Float3*>(dev + o_can),
                                                   reinterpret_cast<InverseWarpCounters*>(dev + o_cnt));
    e = cudaGetLastError();
  }
  if (e == cudaSuccess) e = cudaMemcpyAsync(down, dev, down_bytes, cudaMemcpyDeviceToHost, s);
  cudaFreeAsync(dev, s);
  const cudaError_t es = cudaStreamSynchronize(s);  // the staging buffers are read until here
  if (e == cudaSuccess) e = es;
  NRSLAM_CUDA_RETURN_IF_ERROR(e);
  InverseWarpCounters c;
  std::memcpy(&c, down + o_cnt, sizeof(c));
  std::memcpy(ia.canonical, down + o_can, n * sizeof(Float3));
  std::memcpy(h.out_ids, down + o_ids, n * k * sizeof(std::int32_t));
  std::memcpy(h.out_w, down + o_w, n * k * sizeof(float));
  r->num_unbound = static_cast<std::size_t>(c.unbound);
  r->first_nonfinite = c.first_bad == ~0ull ? -1 : static_cast<std::int64_t>(c.first_bad);
  r->num_recomputed = n;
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
