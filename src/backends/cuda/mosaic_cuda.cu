// CUDA backend of the template map: the shared element functions as kernels on the context's
// stream; z-buffers by atomicMin on 32/64-bit keys; the new-point offsets by a CUB exclusive scan.
#include <cuda_runtime.h>

#include <cub/device/device_scan.cuh>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"
#include "backends/mosaic_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cuda {
namespace {

constexpr int kBlock = 256;
unsigned Blocks(std::size_t n) { return static_cast<unsigned>((n + kBlock - 1) / kBlock); }
cudaStream_t StreamOf(const Context& ctx) { return static_cast<cudaStream_t>(ctx.impl().stream); }

struct Counters {
  unsigned long long a, b, c;
};

// A few counters in device memory, read back after the kernels of a step.
class DeviceCounters {
 public:
  explicit DeviceCounters(cudaStream_t s) : s_(s) {}
  ~DeviceCounters() {
    if (d_) cudaFreeAsync(d_, s_);
  }
  Status Init() {
    NRSLAM_CUDA_RETURN_IF_ERROR(PoolMallocAsync(reinterpret_cast<void**>(&d_), sizeof(Counters), s_));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(d_, 0, sizeof(Counters), s_));
    return Status::Ok();
  }
  Counters* get() { return d_; }
  Status Read(Counters* h) {
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(h, d_, sizeof(Counters), cudaMemcpyDeviceToHost, s_));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(s_));
    return Status::Ok();
  }

 private:
  cudaStream_t s_;
  Counters* d_ = nullptr;
};

__global__ void PrepKernel(kernels::PrepArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(a.K.w) * a.K.h) return;
  kernels::PrepPixel(a, static_cast<int>(i));
}

template <typename T>
__global__ void BlurKernelPass(kernels::BlurKernel k, const T* in, T* out, int w, int h, bool horizontal) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(w) * h) return;
  out[i] = kernels::BlurAt(k, in, w, h, static_cast<int>(i), horizontal);
}

template <typename T>
Status Blur(const Context& ctx, const kernels::BlurKernel& k, const T* in, T* tmp, T* out, int w, int h) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t n = static_cast<std::size_t>(w) * h;
  BlurKernelPass<T><<<Blocks(n), kBlock, 0, s>>>(k, in, tmp, w, h, true);
  NRSLAM_CUDA_CHECK_LAUNCH();
  BlurKernelPass<T><<<Blocks(n), kBlock, 0, s>>>(k, tmp, out, w, h, false);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

__global__ void SplitKernel(const Float3* img, Float3* l0, Float3* l1, Float3* b0, std::size_t n) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  kernels::SplitBands(img, l0, l1, b0, static_cast<int>(i));
}

__global__ void FillKernel64(std::uint64_t* p, std::uint64_t v, std::size_t n) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i < n) p[i] = v;
}

__global__ void ProjectKernel(kernels::IntegrateArgs a, Counters* c) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  std::uint64_t key;
  int pix;
  if (!kernels::ProjectForZBuffer(a, i, &key, &pix)) return;
  atomicMin(reinterpret_cast<unsigned long long*>(a.zbuf + pix), static_cast<unsigned long long>(key));
  atomicAdd(&c->a, 1ull);
}

__global__ void ClassifyKernel(kernels::IntegrateArgs a, Counters* c) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(a.K.w) * a.K.h) return;
  kernels::ClassifyPixel(a, static_cast<int>(i));
  const std::uint8_t s = a.state[i];
  a.new_offset[i] = s == kernels::kPixNew ? 1 : 0;
  if (s == kernels::kPixMerge) atomicAdd(&c->a, 1ull);
  if (s == kernels::kPixConflict) atomicAdd(&c->b, 1ull);
  if (s == kernels::kPixNew) atomicAdd(&c->c, 1ull);
}

__global__ void MergeKernel(kernels::IntegrateArgs a, Counters* c) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(a.K.w) * a.K.h) return;
  if (kernels::MergePixel(a, static_cast<int>(i))) atomicAdd(&c->a, 1ull);
}

__global__ void NewPointsKernel(kernels::IntegrateArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(a.K.w) * a.K.h) return;
  kernels::NewPointAt(a, static_cast<int>(i));
}

__global__ void FixedPointKernel(const Float3* xw, const Float3* warped, Float3* x0, std::size_t n) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i < n) kernels::FixedPointStep(xw, warped, x0, i);
}

__global__ void RenderInitKernel(kernels::RenderArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(a.K.w) * a.K.h) return;
  a.zmin[i] = 0xffffffffu;
  a.best[i] = kernels::kEmptyKey;
}

__global__ void RenderDepthKernel(kernels::RenderArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  int x0, x1, y0, y1;
  if (!kernels::RenderProject(a, i, &x0, &x1, &y0, &y1)) return;
  const Float3 p = a.proj[i];
  const float r2 = a.splat[i] * a.splat[i];
  const std::uint32_t zb = kernels::FloatBits(p.z);
  for (int y = y0; y <= y1; ++y)
    for (int x = x0; x <= x1; ++x) {
      const float du = x - p.x, dv = y - p.y;
      if (du * du + dv * dv <= r2) atomicMin(reinterpret_cast<unsigned int*>(a.zmin + y * a.K.w + x), zb);
    }
}

__global__ void RenderPickKernel(kernels::RenderArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= a.num_points) return;
  const Float3 p = a.proj[i];
  if (!(p.z > 0)) return;
  const float r = a.splat[i], r2 = r * r;
  const int x0 = max(0, static_cast<int>(ceilf(p.x - r))), x1 = min(a.K.w - 1, static_cast<int>(floorf(p.x + r)));
  const int y0 = max(0, static_cast<int>(ceilf(p.y - r))), y1 = min(a.K.h - 1, static_cast<int>(floorf(p.y + r)));
  for (int y = y0; y <= y1; ++y)
    for (int x = x0; x <= x1; ++x) {
      const float du = x - p.x, dv = y - p.y, d2 = du * du + dv * dv;
      if (d2 > r2) continue;
      const int pix = y * a.K.w + x;
      if (p.z > kernels::BitsFloat(a.zmin[pix]) + a.band) continue;
      const unsigned long long key =
          (static_cast<unsigned long long>(kernels::FloatBits(d2)) << 32) | static_cast<std::uint32_t>(i);
      atomicMin(reinterpret_cast<unsigned long long*>(a.best + pix), key);
    }
}

__global__ void RenderResolveKernel(kernels::RenderArgs a) {
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::size_t>(a.K.w) * a.K.h) return;
  kernels::RenderResolve(a, static_cast<int>(i));
}

}  // namespace

Status MosaicPrep(const Context& ctx, const kernels::PrepArgs& a) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  PrepKernel<<<Blocks(static_cast<std::size_t>(a.K.w) * a.K.h), kBlock, 0, StreamOf(ctx)>>>(a);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status MosaicBlur3(const Context& ctx, const kernels::BlurKernel& k, const Float3* in, Float3* tmp, Float3* out, int w,
                   int h) {
  return Blur(ctx, k, in, tmp, out, w, h);
}
Status MosaicBlur1(const Context& ctx, const kernels::BlurKernel& k, const float* in, float* tmp, float* out, int w,
                   int h) {
  return Blur(ctx, k, in, tmp, out, w, h);
}

Status MosaicSplitBands(const Context& ctx, const Float3* img, Float3* l0, Float3* l1, Float3* b0, std::size_t n) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  SplitKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(img, l0, l1, b0, n);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status MosaicProject(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  DeviceCounters c(s);
  NRSLAM_RETURN_IF_ERROR(c.Init());
  FillKernel64<<<Blocks(npix), kBlock, 0, s>>>(a.zbuf, kernels::kEmptyKey, npix);
  NRSLAM_CUDA_CHECK_LAUNCH();
  if (a.num_points > 0) {
    ProjectKernel<<<Blocks(a.num_points), kBlock, 0, s>>>(a, c.get());
    NRSLAM_CUDA_CHECK_LAUNCH();
  }
  Counters h{};
  NRSLAM_RETURN_IF_ERROR(c.Read(&h));
  counts->projected = static_cast<std::size_t>(h.a);
  return Status::Ok();
}

Status MosaicClassify(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  DeviceCounters c(s);
  NRSLAM_RETURN_IF_ERROR(c.Init());
  ClassifyKernel<<<Blocks(npix), kBlock, 0, s>>>(a, c.get());
  NRSLAM_CUDA_CHECK_LAUNCH();
  // Exclusive scan of the new-point flags (in place through a temporary copy of the input).
  std::int32_t* flags = nullptr;
  void* temp = nullptr;
  std::size_t temp_bytes = 0;
  NRSLAM_CUDA_RETURN_IF_ERROR(CUB_NS_QUALIFIER::DeviceScan::ExclusiveSum(nullptr, temp_bytes, a.new_offset, a.new_offset,
                                                            static_cast<int>(npix), s));
  NRSLAM_CUDA_RETURN_IF_ERROR(PoolMallocAsync(reinterpret_cast<void**>(&flags), npix * sizeof(std::int32_t), s));
  cudaError_t e = PoolMallocAsync(&temp, temp_bytes, s);
  if (e == cudaSuccess)
    e = cudaMemcpyAsync(flags, a.new_offset, npix * sizeof(std::int32_t), cudaMemcpyDeviceToDevice, s);
  if (e == cudaSuccess)
    e = CUB_NS_QUALIFIER::DeviceScan::ExclusiveSum(temp, temp_bytes, flags, a.new_offset, static_cast<int>(npix), s);
  cudaFreeAsync(flags, s);
  if (temp) cudaFreeAsync(temp, s);
  NRSLAM_CUDA_RETURN_IF_ERROR(e);
  Counters h{};
  NRSLAM_RETURN_IF_ERROR(c.Read(&h));
  counts->merged = static_cast<std::size_t>(h.a);
  counts->conflicts = static_cast<std::size_t>(h.b);
  counts->added = static_cast<std::size_t>(h.c);
  return Status::Ok();
}

Status MosaicMerge(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  DeviceCounters c(s);
  NRSLAM_RETURN_IF_ERROR(c.Init());
  MergeKernel<<<Blocks(static_cast<std::size_t>(a.K.w) * a.K.h), kBlock, 0, s>>>(a, c.get());
  NRSLAM_CUDA_CHECK_LAUNCH();
  Counters h{};
  NRSLAM_RETURN_IF_ERROR(c.Read(&h));
  counts->color_updated = static_cast<std::size_t>(h.a);
  return Status::Ok();
}

Status MosaicNewPoints(const Context& ctx, const kernels::IntegrateArgs& a) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  NewPointsKernel<<<Blocks(static_cast<std::size_t>(a.K.w) * a.K.h), kBlock, 0, StreamOf(ctx)>>>(a);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status MosaicFixedPoint(const Context& ctx, const Float3* xw, const Float3* warped, Float3* x0, std::size_t n) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  FixedPointKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(xw, warped, x0, n);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status MosaicRender(const Context& ctx, const kernels::RenderArgs& a) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  RenderInitKernel<<<Blocks(npix), kBlock, 0, s>>>(a);
  NRSLAM_CUDA_CHECK_LAUNCH();
  if (a.num_points > 0) {
    RenderDepthKernel<<<Blocks(a.num_points), kBlock, 0, s>>>(a);
    NRSLAM_CUDA_CHECK_LAUNCH();
    RenderPickKernel<<<Blocks(a.num_points), kBlock, 0, s>>>(a);
    NRSLAM_CUDA_CHECK_LAUNCH();
  }
  RenderResolveKernel<<<Blocks(npix), kBlock, 0, s>>>(a);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
