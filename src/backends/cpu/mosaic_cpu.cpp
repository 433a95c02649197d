// CPU (TBB) backend of the template map: the shared element functions in parallel loops; the
// z-buffers use atomic min on 32/64-bit keys (std::atomic_ref), the new-point scan is serial.
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>
#include <atomic>
#include <vector>

#include "backends/mosaic_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cpu {
namespace {

template <typename T>
void AtomicMin(T* p, T v) {
  std::atomic_ref<T> a(*p);
  T cur = a.load(std::memory_order_relaxed);
  while (v < cur && !a.compare_exchange_weak(cur, v, std::memory_order_relaxed)) {
  }
}

template <typename F>
void ForRange(const Context& ctx, std::size_t n, std::size_t grain, F&& f) {
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, grain), [&](const auto& r) {
      for (std::size_t i = r.begin(); i < r.end(); ++i) f(i);
    });
  });
}

template <typename F>
std::size_t CountRange(const Context& ctx, std::size_t n, std::size_t grain, F&& f) {
  std::size_t total = 0;
  ctx.impl().Run([&] {
    total = tbb::parallel_reduce(
        tbb::blocked_range<std::size_t>(0, n, grain), std::size_t{0},
        [&](const auto& r, std::size_t acc) {
          for (std::size_t i = r.begin(); i < r.end(); ++i) acc += f(i) ? 1 : 0;
          return acc;
        },
        [](std::size_t x, std::size_t y) { return x + y; });
  });
  return total;
}

template <typename T>
void Blur(const Context& ctx, const kernels::BlurKernel& k, const T* in, T* tmp, T* out, int w, int h) {
  const std::size_t n = static_cast<std::size_t>(w) * h;
  ForRange(ctx, n, 4096, [&](std::size_t i) { tmp[i] = kernels::BlurAt(k, in, w, h, static_cast<int>(i), true); });
  ForRange(ctx, n, 4096, [&](std::size_t i) { out[i] = kernels::BlurAt(k, tmp, w, h, static_cast<int>(i), false); });
}

}  // namespace

Status MosaicPrep(const Context& ctx, const kernels::PrepArgs& a) {
  ForRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096,
           [&](std::size_t i) { kernels::PrepPixel(a, static_cast<int>(i)); });
  return Status::Ok();
}

Status MosaicBlur3(const Context& ctx, const kernels::BlurKernel& k, const Float3* in, Float3* tmp, Float3* out, int w,
                   int h) {
  Blur(ctx, k, in, tmp, out, w, h);
  return Status::Ok();
}
Status MosaicBlur1(const Context& ctx, const kernels::BlurKernel& k, const float* in, float* tmp, float* out, int w,
                   int h) {
  Blur(ctx, k, in, tmp, out, w, h);
  return Status::Ok();
}

Status MosaicSplitBands(const Context& ctx, const Float3* img, Float3* l0, Float3* l1, Float3* b0, std::size_t n) {
  ForRange(ctx, n, 8192, [&](std::size_t i) { kernels::SplitBands(img, l0, l1, b0, static_cast<int>(i)); });
  return Status::Ok();
}

Status MosaicProject(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  std::fill(a.zbuf, a.zbuf + npix, kernels::kEmptyKey);
  counts->projected = CountRange(ctx, a.num_points, 8192, [&](std::size_t i) {
    std::uint64_t key;
    int pix;
    if (!kernels::ProjectForZBuffer(a, i, &key, &pix)) return false;
    AtomicMin(a.zbuf + pix, key);
    return true;
  });
  return Status::Ok();
}

Status MosaicClassify(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  ForRange(ctx, npix, 4096, [&](std::size_t i) { kernels::ClassifyPixel(a, static_cast<int>(i)); });
  std::size_t merged = 0, conflicts = 0;
  std::int32_t run = 0;
  for (std::size_t i = 0; i < npix; ++i) {
    const std::uint8_t s = a.state[i];
    a.new_offset[i] = run;
    run += s == kernels::kPixNew ? 1 : 0;
    merged += s == kernels::kPixMerge ? 1 : 0;
    conflicts += s == kernels::kPixConflict ? 1 : 0;
  }
  counts->merged = merged;
  counts->conflicts = conflicts;
  counts->added = static_cast<std::size_t>(run);
  return Status::Ok();
}

Status MosaicMerge(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  counts->color_updated = CountRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096,
                                     [&](std::size_t i) { return kernels::MergePixel(a, static_cast<int>(i)); });
  return Status::Ok();
}

Status MosaicNewPoints(const Context& ctx, const kernels::IntegrateArgs& a) {
  ForRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096,
           [&](std::size_t i) { kernels::NewPointAt(a, static_cast<int>(i)); });
  return Status::Ok();
}

Status MosaicFixedPoint(const Context& ctx, const Float3* xw, const Float3* warped, Float3* x0, std::size_t n) {
  ForRange(ctx, n, 8192, [&](std::size_t i) { kernels::FixedPointStep(xw, warped, x0, i); });
  return Status::Ok();
}

Status MosaicRender(const Context& ctx, const kernels::RenderArgs& a) {
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  std::fill(a.zmin, a.zmin + npix, 0xffffffffu);
  std::fill(a.best, a.best + npix, kernels::kEmptyKey);
  // Pass 1: nearest depth over each point's disc.
  ForRange(ctx, a.num_points, 4096, [&](std::size_t i) {
    int x0, x1, y0, y1;
    if (!kernels::RenderProject(a, i, &x0, &x1, &y0, &y1)) return;
    const Float3 p = a.proj[i];
    const float r2 = a.splat[i] * a.splat[i];
    const std::uint32_t zb = kernels::FloatBits(p.z);
    for (int y = y0; y <= y1; ++y)
      for (int x = x0; x <= x1; ++x) {
        const float du = x - p.x, dv = y - p.y;
        if (du * du + dv * dv <= r2) AtomicMin(a.zmin + y * a.K.w + x, zb);
      }
  });
  // Pass 2: within the band behind the nearest depth, the point nearest the pixel centre.
  ForRange(ctx, a.num_points, 4096, [&](std::size_t i) {
    const Float3 p = a.proj[i];
    if (!(p.z > 0)) return;
    const float r = a.splat[i], r2 = r * r;
    const int x0 = std::max(0, static_cast<int>(std::ceil(p.x - r))), x1 = std::min(a.K.w - 1, static_cast<int>(std::floor(p.x + r)));
    const int y0 = std::max(0, static_cast<int>(std::ceil(p.y - r))), y1 = std::min(a.K.h - 1, static_cast<int>(std::floor(p.y + r)));
    for (int y = y0; y <= y1; ++y)
      for (int x = x0; x <= x1; ++x) {
        const float du = x - p.x, dv = y - p.y, d2 = du * du + dv * dv;
        if (d2 > r2) continue;
        const int pix = y * a.K.w + x;
        if (p.z > kernels::BitsFloat(a.zmin[pix]) + a.band) continue;
        AtomicMin(a.best + pix, (static_cast<std::uint64_t>(kernels::FloatBits(d2)) << 32) | static_cast<std::uint32_t>(i));
      }
  });
  ForRange(ctx, npix, 4096, [&](std::size_t i) { kernels::RenderResolve(a, static_cast<int>(i)); });
  return Status::Ok();
}

}  // namespace nrslam::backends::cpu
