#include "stereo/speckle_filter.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <limits>

#include "context_impl.hpp"
#include "kernels/stereo_kernels.hpp"

namespace nrslam::stereo {
namespace {

// Root of i with path halving (single-threaded use on a strip, or after all unions).
inline std::int32_t Find(std::int32_t* parent, std::int32_t i) {
  while (parent[i] != i) {
    parent[i] = parent[parent[i]];
    i = parent[i];
  }
  return i;
}

// Union by the smaller index (roots are the smallest index of their region).
inline void Unite(std::int32_t* parent, std::int32_t a, std::int32_t b) {
  a = Find(parent, a);
  b = Find(parent, b);
  if (a == b) return;
  if (a < b)
    parent[b] = a;
  else
    parent[a] = b;
}

}  // namespace

void SpeckleFilter(const Context& ctx, float* disp, float* conf, std::uint8_t* valid, int w, int h, int window,
                   float range, SpeckleWork* work) {
  if (window <= 0 || w <= 0 || h <= 0) return;
  const std::size_t n = static_cast<std::size_t>(w) * h;
  work->parent.resize(n);
  work->size.resize(n);
  std::int32_t* parent = work->parent.data();
  std::int32_t* size = work->size.data();
  const int threads = std::max(1, ctx.valid() ? ctx.num_threads() : 1);
  const int strips = std::min(h, 4 * threads);
  const int rows_per = (h + strips - 1) / strips;
  auto run = [&](auto&& f) {
    if (ctx.valid())
      ctx.impl().Run(f);
    else
      f();
  };
  run([&] {
    // 1. Unions inside each strip (rows [y0, y1)), strips in parallel.
    tbb::parallel_for(0, strips, [&](int s) {
      const int y0 = s * rows_per, y1 = std::min(h, y0 + rows_per);
      for (int y = y0; y < y1; ++y)
        for (int x = 0; x < w; ++x) {
          const std::int32_t i = y * w + x;
          parent[i] = i;
          size[i] = 0;
        }
      for (int y = y0; y < y1; ++y)
        for (int x = 0; x < w; ++x) {
          const std::int32_t i = y * w + x;
          if (!valid[i]) continue;
          const float d = disp[i];
          if (x + 1 < w && valid[i + 1] && kernels::SpeckleLinked(d, disp[i + 1], range)) Unite(parent, i, i + 1);
          if (y + 1 < y1 && valid[i + w] && kernels::SpeckleLinked(d, disp[i + w], range)) Unite(parent, i, i + w);
        }
    });
  });
  // 2. Unions across the strip borders (few pixels: serial).
  for (int s = 1; s < strips; ++s) {
    const int y = s * rows_per;
    if (y >= h) break;
    for (int x = 0; x < w; ++x) {
      const std::int32_t i = (y - 1) * w + x, j = i + w;
      if (valid[i] && valid[j] && kernels::SpeckleLinked(disp[i], disp[j], range)) Unite(parent, i, j);
    }
  }
  // 3. Region sizes (serial: a large region would make parallel counters contend), then the
  //    small regions are invalidated in parallel.
  for (std::size_t i = 0; i < n; ++i) {
    if (!valid[i]) continue;
    const std::int32_t root = Find(parent, static_cast<std::int32_t>(i));
    parent[i] = root;
    ++size[root];
  }
  run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, 4096), [&](const tbb::blocked_range<std::size_t>& r) {
      for (std::size_t i = r.begin(); i < r.end(); ++i) {
        if (!valid[i]) continue;
        // Step 3 set parent[i] to the root of every valid pixel.
        if (size[parent[i]] < window) {
          disp[i] = std::numeric_limits<float>::quiet_NaN();
          conf[i] = 0.0f;
          valid[i] = 0;
        }
      }
    });
  });
}

}  // namespace nrslam::stereo
