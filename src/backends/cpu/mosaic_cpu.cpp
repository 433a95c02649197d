// CPU (TBB) backend of the template map: the shared element functions in parallel loops; the
// z-buffers use atomic min on 32/64-bit keys (std::atomic_ref).
//
// The image passes run row by row (no per-pixel division), the blurs as row-wise loops over the
// floats of a row that the compiler vectorises, the new-point scan in row blocks. Each output
// element is computed by the same floating-point operations in the same order as the element
// functions of kernels/mosaic_kernels.hpp, so the results are bit-identical to them.
// NRSLAM_MOSAIC_CPU_REFERENCE=1 runs the element functions pixel by pixel instead (read per call;
// the tests compare the two).
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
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

bool Reference() {
  const char* v = std::getenv("NRSLAM_MOSAIC_CPU_REFERENCE");
  return v != nullptr && v[0] != '\0' && v[0] != '0';
}

// Rows [0, h) in blocks of `rows`, in parallel; f(y0, y1).
template <typename F>
void ForRows(const Context& ctx, int h, int rows, F&& f) {
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h, rows), [&](const auto& r) { f(r.begin(), r.end()); });
  });
}

template <typename T>
void BlurReference(const Context& ctx, const kernels::BlurKernel& k, const T* in, T* tmp, T* out, int w, int h) {
  const std::size_t n = static_cast<std::size_t>(w) * h;
  ForRange(ctx, n, 4096, [&](std::size_t i) { tmp[i] = kernels::BlurAt(k, in, w, h, static_cast<int>(i), true); });
  ForRange(ctx, n, 4096, [&](std::size_t i) { out[i] = kernels::BlurAt(k, tmp, w, h, static_cast<int>(i), false); });
}

// kernels::BlurAt, horizontal, for row y: interior pixels as loops over the row's floats (C per
// pixel), one tap at a time (acc = in w_0, then acc + w_j in[-j], acc + w_j in[+j], then
// acc * inv_mass: BlurAt's operations in BlurAt's order); the border pixels by BlurAt itself.
template <typename T, int C>
void BlurRowH(const kernels::BlurKernel& k, const T* in, T* out, int w, int h, int y) {
  const int R = k.radius;
  const float* __restrict r = reinterpret_cast<const float*>(in + static_cast<std::size_t>(y) * w);
  float* __restrict o = reinterpret_cast<float*>(out + static_cast<std::size_t>(y) * w);
  const int xi0 = std::min(R, w), xi1 = std::max(xi0, w - R);  // interior [xi0, xi1)
  for (int x = 0; x < xi0; ++x) out[y * w + x] = kernels::BlurAt(k, in, w, h, y * w + x, true);
  for (int x = xi1; x < w; ++x) out[y * w + x] = kernels::BlurAt(k, in, w, h, y * w + x, true);
  if (xi1 <= xi0) return;
  const int e0 = xi0 * C, e1 = xi1 * C;
  const float w0 = k.w[0], inv = k.inv_mass;
  for (int e = e0; e < e1; ++e) o[e] = r[e] * w0;
  for (int j = 1; j <= R; ++j) {
    const float wj = k.w[j];
    const int off = j * C;
    for (int e = e0; e < e1; ++e) {
      float acc = o[e];
      acc = acc + wj * r[e - off];
      acc = acc + wj * r[e + off];
      o[e] = acc;
    }
  }
  for (int e = e0; e < e1; ++e) o[e] = o[e] * inv;
}

// kernels::BlurAt, vertical, for row y, over the row's floats. Interior rows: as BlurRowH; border
// rows: BlurAt's renormalised sum (acc = 0, + w_|j| in[j] over the rows inside, * (1 / mass)).
template <int C>
void BlurRowV(const kernels::BlurKernel& k, const float* in, float* out, int w, int h, int y) {
  const int R = k.radius;
  const std::size_t W = static_cast<std::size_t>(w) * C;
  const float* __restrict c = in + y * W;
  float* __restrict o = out + y * W;
  if (y - R >= 0 && y + R < h) {
    const float w0 = k.w[0], inv = k.inv_mass;
    for (std::size_t e = 0; e < W; ++e) o[e] = c[e] * w0;
    for (int j = 1; j <= R; ++j) {
      const float wj = k.w[j];
      const float* __restrict up = c - j * W;
      const float* __restrict dn = c + j * W;
      for (std::size_t e = 0; e < W; ++e) {
        float acc = o[e];
        acc = acc + wj * up[e];
        acc = acc + wj * dn[e];
        o[e] = acc;
      }
    }
    for (std::size_t e = 0; e < W; ++e) o[e] = o[e] * inv;
    return;
  }
  for (std::size_t e = 0; e < W; ++e) o[e] = 0.f;
  float mass = 0;
  for (int j = -R; j <= R; ++j) {
    const int cc = y + j;
    if (cc < 0 || cc >= h) continue;
    const float wt = k.w[j < 0 ? -j : j];
    const float* __restrict src = in + cc * W;
    for (std::size_t e = 0; e < W; ++e) o[e] = o[e] + wt * src[e];
    mass += wt;
  }
  const float s = 1.f / mass;
  for (std::size_t e = 0; e < W; ++e) o[e] = o[e] * s;
}

template <typename T, int C>
void Blur(const Context& ctx, const kernels::BlurKernel& k, const T* in, T* tmp, T* out, int w, int h) {
  if (Reference()) return BlurReference(ctx, k, in, tmp, out, w, h);
  ForRows(ctx, h, 8, [&](int y0, int y1) {
    for (int y = y0; y < y1; ++y) BlurRowH<T, C>(k, in, tmp, w, h, y);
  });
  ForRows(ctx, h, 8, [&](int y0, int y1) {
    for (int y = y0; y < y1; ++y)
      BlurRowV<C>(k, reinterpret_cast<const float*>(tmp), reinterpret_cast<float*>(out), w, h, y);
  });
}

}  // namespace

Status MosaicPrep(const Context& ctx, const kernels::PrepArgs& a) {
  if (Reference()) {
    ForRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096,
             [&](std::size_t i) { kernels::PrepPixel(a, static_cast<int>(i)); });
    return Status::Ok();
  }
  ForRows(ctx, a.K.h, 8, [&](int y0, int y1) {
    for (int y = y0; y < y1; ++y)
      for (int x = 0; x < a.K.w; ++x) kernels::PrepPixelAt(a, x, y);
  });
  return Status::Ok();
}

Status MosaicBlur3(const Context& ctx, const kernels::BlurKernel& k, const Float3* in, Float3* tmp, Float3* out, int w,
                   int h) {
  Blur<Float3, 3>(ctx, k, in, tmp, out, w, h);
  return Status::Ok();
}
Status MosaicBlur1(const Context& ctx, const kernels::BlurKernel& k, const float* in, float* tmp, float* out, int w,
                   int h) {
  Blur<float, 1>(ctx, k, in, tmp, out, w, h);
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
  if (!Reference()) {
    // Row blocks: classify and count; exclusive scan of the blocks' new-point counts; offsets.
    const int w = a.K.w, h = a.K.h, rows = 8;
    const int blocks = (h + rows - 1) / rows;
    std::vector<std::size_t> cnt(3 * static_cast<std::size_t>(blocks) + 1, 0);  // new, merged, conflicts
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, blocks, 1), [&](const auto& r) {
        for (int b = r.begin(); b < r.end(); ++b) {
          const int y0 = b * rows, y1 = std::min(h, y0 + rows);
          std::size_t nn = 0, nm = 0, nc = 0;
          for (int y = y0; y < y1; ++y)
            for (int x = 0; x < w; ++x) {
              const int i = y * w + x;
              float Ds = 0;
              kernels::ClassifyPixelAt(a, x, y, &Ds);
              const std::uint8_t s = a.state[i];
              nn += s == kernels::kPixNew ? 1 : 0;
              nc += s == kernels::kPixConflict ? 1 : 0;
              if (s == kernels::kPixMerge) {
                // The geometry of the merge now (MosaicMerge does the colour, after the blurs of
                // W_max): it writes only the winner's canon / normal / tweight / radius, which no
                // other pixel's classification reads.
                ++nm;
                const std::int32_t p = kernels::KeyIndex(a.zbuf[i]);
                kernels::MergeGeometry(a, i, p, a.proj[p], Ds);
              }
            }
          cnt[3 * b] = nn;
          cnt[3 * b + 1] = nm;
          cnt[3 * b + 2] = nc;
        }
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
  if (Reference()) {
    counts->color_updated = CountRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096,
                                       [&](std::size_t i) { return kernels::MergePixel(a, static_cast<int>(i)); });
    return Status::Ok();
  }
  // The geometry was merged by MosaicClassify; the colour here.
  counts->color_updated = CountRange(ctx, static_cast<std::size_t>(a.K.w) * a.K.h, 4096, [&](std::size_t i) {
    if (a.state[i] != kernels::kPixMerge) return false;
    const std::int32_t p = kernels::KeyIndex(a.zbuf[i]);
    return kernels::MergeColour(a, static_cast<int>(i), p, a.proj[p]);
  });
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
