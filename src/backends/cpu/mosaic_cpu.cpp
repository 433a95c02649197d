// CPU (TBB) backend of the template map: the shared element functions in parallel loops; the
// z-buffers use atomic min on 32/64-bit keys (std::atomic_ref).
//
// The image passes run row by row (mosaic_cpu_rows.inc: no per-pixel division, the blurs and the
// band split as loops over the floats of a row that the compiler vectorises, AVX2 where the CPU has
// it), the new-point scan in row blocks, the geometry of a merge during the classification. Each
// output element is computed by the same floating-point operations in the same order as the
// element functions of kernels/mosaic_kernels.hpp, so the results are bit-identical to them.
// NRSLAM_MOSAIC_CPU_REFERENCE=1 runs the element functions pixel by pixel instead (read per call;
// it must not change during one Integrate; the tests compare the two).
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <string_view>
#include <vector>

#include "backends/mosaic_ops.hpp"
#include "context_impl.hpp"
#include "env_flag.hpp"

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define NRSLAM_MOSAIC_X86 1
#else
#define NRSLAM_MOSAIC_X86 0
#endif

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

// Sums f(begin, end) over a partition of [0, n) in parallel.
template <typename F>
std::size_t SumRanges(const Context& ctx, std::size_t n, std::size_t grain, F&& f) {
  std::size_t total = 0;
  ctx.impl().Run([&] {
    total = tbb::parallel_reduce(
        tbb::blocked_range<std::size_t>(0, n, grain), std::size_t{0},
        [&](const auto& r, std::size_t acc) { return acc + f(r.begin(), r.end()); },
        [](std::size_t x, std::size_t y) { return x + y; });
  });
  return total;
}

// How many i in [0, n) have f(i) true, in parallel.
template <typename F>
std::size_t CountRange(const Context& ctx, std::size_t n, std::size_t grain, F&& f) {
  return SumRanges(ctx, n, grain, [&](std::size_t i0, std::size_t i1) {
    std::size_t c = 0;
    for (std::size_t i = i0; i < i1; ++i) c += f(i) ? 1 : 0;
    return c;
  });
}

// Rows [0, h) in blocks of `rows`, in parallel; f(y0, y1).
template <typename F>
void ForRows(const Context& ctx, int h, int rows, F&& f) {
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h, rows), [&](const auto& r) { f(r.begin(), r.end()); });
  });
}

struct RowKernels {
  void (*blur_h1)(const kernels::BlurKernel&, const float*, float*, int, int, int, int);
  void (*blur_h3)(const kernels::BlurKernel&, const Float3*, Float3*, int, int, int, int);
  void (*blur_v)(const kernels::BlurKernel&, const float*, float*, std::size_t, int, int, int);
  void (*split)(const Float3*, Float3*, const Float3*, Float3*, std::size_t, std::size_t);
  void (*prep)(const kernels::PrepArgs&, const float*, const float*, int, int);
  std::size_t (*project)(const kernels::IntegrateArgs&, std::size_t, std::size_t);
  void (*classify)(const kernels::IntegrateArgs&, int, int, std::size_t*);
  std::size_t (*merge_colour)(const kernels::IntegrateArgs&, std::size_t, std::size_t);
};

namespace generic {
#include "backends/cpu/mosaic_cpu_rows.inc"
}  // namespace generic

#if NRSLAM_MOSAIC_X86
#pragma GCC push_options
#pragma GCC target("avx2")
namespace avx2 {
#include "backends/cpu/mosaic_cpu_rows.inc"
}  // namespace avx2
#pragma GCC pop_options
#endif

// The row kernels for this CPU; NRSLAM_MOSAIC_CPU_ISA=generic keeps the baseline instruction set
// (read per call, as NRSLAM_MOSAIC_CPU_REFERENCE).
const RowKernels& Rows() {
#if NRSLAM_MOSAIC_X86
  static const bool has_avx2 = __builtin_cpu_supports("avx2");
  const char* v = std::getenv("NRSLAM_MOSAIC_CPU_ISA");
  const bool generic_only = v != nullptr && std::string_view(v) == "generic";
  if (has_avx2 && !generic_only) return avx2::kRowKernels;
#endif
  return generic::kRowKernels;
}

bool Reference() { return detail::EnvFlag("NRSLAM_MOSAIC_CPU_REFERENCE"); }

template <typename T>
void BlurReference(const Context& ctx, const kernels::BlurKernel& k, const T* in, T* tmp, T* out, int w, int h) {
  const std::size_t n = static_cast<std::size_t>(w) * h;
  ForRange(ctx, n, 4096, [&](std::size_t i) { tmp[i] = kernels::BlurAt(k, in, w, h, static_cast<int>(i), true); });
  ForRange(ctx, n, 4096, [&](std::size_t i) { out[i] = kernels::BlurAt(k, tmp, w, h, static_cast<int>(i), false); });
}

constexpr int kRowBlock = 8;

}  // namespace

Status MosaicPrep(const Context& ctx, const kernels::PrepArgs& a) {
  if (Reference()) {
    ForRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096,
             [&](std::size_t i) { kernels::PrepPixel(a, static_cast<int>(i)); });
    return Status::Ok();
  }
  // (px - cx) / fx per column, (py - cy) / fy per row: kernels::PrepDivide's values.
  const kernels::PrepDivide d{a.K};
  std::vector<float> qx(a.K.w), qy(a.K.h);
  for (int x = 0; x < a.K.w; ++x) qx[x] = d.qx(x);
  for (int y = 0; y < a.K.h; ++y) qy[y] = d.qy(y);
  const auto& rk = Rows();
  ForRows(ctx, a.K.h, kRowBlock, [&](int y0, int y1) { rk.prep(a, qx.data(), qy.data(), y0, y1); });
  return Status::Ok();
}

Status MosaicBlur3(const Context& ctx, const kernels::BlurKernel& k, const Float3* in, Float3* tmp, Float3* out, int w,
                   int h) {
  if (Reference()) {
    BlurReference(ctx, k, in, tmp, out, w, h);
    return Status::Ok();
  }
  const auto& rk = Rows();
  ForRows(ctx, h, kRowBlock, [&](int y0, int y1) { rk.blur_h3(k, in, tmp, w, h, y0, y1); });
  ForRows(ctx, h, kRowBlock, [&](int y0, int y1) {
    rk.blur_v(k, reinterpret_cast<const float*>(tmp), reinterpret_cast<float*>(out), 3 * static_cast<std::size_t>(w),
              h, y0, y1);
  });
  return Status::Ok();
}
Status MosaicBlur1(const Context& ctx, const kernels::BlurKernel& k, const float* in, float* tmp, float* out, int w,
                   int h) {
  if (Reference()) {
    BlurReference(ctx, k, in, tmp, out, w, h);
    return Status::Ok();
  }
  const auto& rk = Rows();
  ForRows(ctx, h, kRowBlock, [&](int y0, int y1) { rk.blur_h1(k, in, tmp, w, h, y0, y1); });
  ForRows(ctx, h, kRowBlock,
          [&](int y0, int y1) { rk.blur_v(k, tmp, out, static_cast<std::size_t>(w), h, y0, y1); });
  return Status::Ok();
}

Status MosaicSplitBands(const Context& ctx, const Float3* img, Float3* l0, Float3* l1, Float3* b0, std::size_t n) {
  if (Reference()) {
    ForRange(ctx, n, 8192, [&](std::size_t i) { kernels::SplitBands(img, l0, l1, b0, static_cast<int>(i)); });
    return Status::Ok();
  }
  const auto& rk = Rows();
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, 8192),
                      [&](const auto& r) { rk.split(img, l0, l1, b0, r.begin(), r.end()); });
  });
  return Status::Ok();
}

Status MosaicProject(const Context& ctx, const kernels::IntegrateArgs& a, MosaicCounts* counts) {
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  std::fill(a.zbuf, a.zbuf + npix, kernels::kEmptyKey);
  if (!Reference()) {
    const auto& rk = Rows();
    counts->projected =
        SumRanges(ctx, a.num_points, 8192, [&](std::size_t i0, std::size_t i1) { return rk.project(a, i0, i1); });
    return Status::Ok();
  }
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
  if (!Reference()) {
    // Row blocks: classify (and merge the geometry) and count; exclusive scan of the blocks'
    // new-point counts; the offsets of each block from its first.
    const int w = a.K.w, h = a.K.h, rows = kRowBlock;
    const int blocks = (h + rows - 1) / rows;
    std::vector<std::size_t> cnt(3 * static_cast<std::size_t>(blocks), 0);  // new, merged, conflicts
    const auto& rk = Rows();
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, blocks, 1), [&](const auto& r) {
        for (int b = r.begin(); b < r.end(); ++b) rk.classify(a, b * rows, std::min(h, b * rows + rows), &cnt[3 * b]);
      });
    });
    std::vector<std::int32_t> first(blocks);
    std::int32_t run = 0;
    std::size_t merged = 0, conflicts = 0;
    for (int b = 0; b < blocks; ++b) {
      first[b] = run;
      run += static_cast<std::int32_t>(cnt[3 * b]);
      merged += cnt[3 * b + 1];
      conflicts += cnt[3 * b + 2];
    }
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, blocks, 1), [&](const auto& r) {
        for (int b = r.begin(); b < r.end(); ++b) {
          const std::size_t i0 = static_cast<std::size_t>(b) * rows * w;
          const std::size_t i1 = std::min(npix, i0 + static_cast<std::size_t>(rows) * w);
          std::int32_t o = first[b];
          for (std::size_t i = i0; i < i1; ++i) {
            a.new_offset[i] = o;
            o += a.state[i] == kernels::kPixNew ? 1 : 0;
          }
        }
      });
    });
    counts->merged = merged;
    counts->conflicts = conflicts;
    counts->added = static_cast<std::size_t>(run);
    return Status::Ok();
  }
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
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  if (Reference()) {
    counts->color_updated =
        CountRange(ctx, npix, 4096, [&](std::size_t i) { return kernels::MergePixel(a, static_cast<int>(i)); });
    return Status::Ok();
  }
  // The geometry was merged by MosaicClassify; the colour here.
  const auto& rk = Rows();
  counts->color_updated =
      SumRanges(ctx, npix, 4096, [&](std::size_t i0, std::size_t i1) { return rk.merge_colour(a, i0, i1); });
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
