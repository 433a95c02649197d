// Host speckle filter (see speckle_filter.hpp): union-find over horizontal runs of linked pixels.
// Per row, the horizontal and vertical link masks are computed first (loops the compiler
// vectorises); the runs of each row are maximal sequences of horizontally linked valid pixels;
// two runs of adjacent rows are united when a column of their overlap is vertically linked. Rows
// are processed in strips in parallel (runs and unions inside a strip), then the strip borders
// are united, then the regions smaller than the window are invalidated.
#include "stereo/speckle_filter.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <limits>

#include "context_impl.hpp"
#include "kernels/stereo_kernels.hpp"

namespace nrslam::detail {

namespace {

using Run = SpeckleWorkspace::Run;

std::int32_t Find(Run* runs, std::int32_t a) {
  while (runs[a].parent != a) {
    runs[a].parent = runs[runs[a].parent].parent;
    a = runs[a].parent;
  }
  return a;
}
void Unite(Run* runs, std::int32_t a, std::int32_t b) {
  a = Find(runs, a);
  b = Find(runs, b);
  if (a == b) return;
  if (a > b) std::swap(a, b);
  runs[b].parent = a;
  runs[a].size += runs[b].size;
}

// kernels::SpeckleLinked of every pixel pair (x, x + step) of a row, as 0 / 1 (both valid).
void LinkRow(const float* d, const std::uint8_t* v, std::ptrdiff_t step, int n, float range, std::uint8_t* out) {
  for (int x = 0; x < n; ++x) {
    const float diff = d[x] - d[x + step];
    const bool linked = (diff < 0 ? -diff : diff) <= range;
    out[x] = static_cast<std::uint8_t>((v[x] != 0) & (v[x + step] != 0) & linked);
  }
}

// Runs of row y into `runs` (appended; their parent is their own index, size their length).
void RowRuns(const std::uint8_t* valid, const std::uint8_t* hlink, int w, int y, std::vector<Run>* runs) {
  const std::uint8_t* v = valid + static_cast<std::size_t>(y) * w;
  int x = 0;
  while (x < w) {
    if (!v[x]) {
      ++x;
      continue;
    }
    const int start = x;
    while (x + 1 < w && hlink[x]) ++x;
    const std::int32_t id = static_cast<std::int32_t>(runs->size());
    runs->push_back(Run{y, start, x + 1, id, x + 1 - start});
    ++x;
  }
}

// Unites the runs [a0, a1) of row y with the runs [b0, b1) of row y + 1 where a column of their
// overlap is vertically linked (vlink[x]: (x, y) with (x, y + 1)).
void UniteRows(Run* runs, std::int32_t a0, std::int32_t a1, std::int32_t b0, std::int32_t b1,
               const std::uint8_t* vlink) {
  std::int32_t a = a0, b = b0;
  while (a < a1 && b < b1) {
    const int lo = std::max(runs[a].x0, runs[b].x0), hi = std::min(runs[a].x1, runs[b].x1);
    if (lo < hi) {
      bool any = false;
      for (int x = lo; x < hi && !any; ++x) any = vlink[x] != 0;
      if (any) Unite(runs, a, b);
    }
    if (runs[a].x1 < runs[b].x1)
      ++a;
    else
      ++b;
  }
}

}  // namespace

void SpeckleFilter(const Context& ctx, float* disp, float* conf, std::uint8_t* valid, int w, int h, int window,
                   float range, SpeckleWorkspace* ws, int strips) {
  if (window <= 0 || w <= 0 || h <= 0) return;
  int ns = strips;
  if (ns <= 0) {
    ctx.impl().Run([&] { ns = tbb::this_task_arena::max_concurrency(); });
    ns = std::min(ns, h / 16);
  }
  ns = std::clamp(ns, 1, h);
  if (static_cast<int>(ws->strips.size()) < ns) ws->strips.resize(ns);
  const std::size_t wpad = static_cast<std::size_t>(w) + 64;
  for (int s = 0; s < ns; ++s) {
    SpeckleWorkspace::Strip& st = ws->strips[s];
    st.r0 = static_cast<int>(static_cast<long long>(h) * s / ns);
    st.r1 = static_cast<int>(static_cast<long long>(h) * (s + 1) / ns);
    if (st.links.size() < 2 * wpad) st.links.resize(2 * wpad);
  }
  // Runs of every strip and the unions inside it; run ids local to the strip.
  auto strip_runs = [&](int s) {
    SpeckleWorkspace::Strip& st = ws->strips[s];
    st.runs.clear();
    st.row_begin.assign(static_cast<std::size_t>(st.r1 - st.r0) + 1, 0);
    std::uint8_t* hl = st.links.data();
    std::uint8_t* vl = hl + wpad;
    for (int y = st.r0; y < st.r1; ++y) {
      const std::size_t row = static_cast<std::size_t>(y) * w;
      if (w > 1) LinkRow(disp + row, valid + row, 1, w - 1, range, hl);
      st.row_begin[y - st.r0] = static_cast<std::int32_t>(st.runs.size());
      RowRuns(valid, hl, w, y, &st.runs);
    }
    st.row_begin[st.r1 - st.r0] = static_cast<std::int32_t>(st.runs.size());
    for (int y = st.r0; y + 1 < st.r1; ++y) {
      const std::size_t row = static_cast<std::size_t>(y) * w;
      LinkRow(disp + row, valid + row, w, w, range, vl);
      UniteRows(st.runs.data(), st.row_begin[y - st.r0], st.row_begin[y - st.r0 + 1], st.row_begin[y - st.r0 + 1],
                st.row_begin[y - st.r0 + 2], vl);
    }
  };
  if (ns == 1) {
    strip_runs(0);
  } else {
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, ns, 1), [&](const tbb::blocked_range<int>& r) {
        for (int s = r.begin(); s < r.end(); ++s) strip_runs(s);
      });
    });
  }
  // All runs in one array (strip by strip, ids shifted), then the unions across strip borders.
  std::vector<Run>& all = ws->all;
  all.clear();
  std::vector<std::int32_t> first(ns + 1, 0);
  for (int s = 0; s < ns; ++s) {
    const SpeckleWorkspace::Strip& st = ws->strips[s];
    first[s] = static_cast<std::int32_t>(all.size());
    for (Run r : st.runs) {
      r.parent += first[s];
      all.push_back(r);
    }
  }
  first[ns] = static_cast<std::int32_t>(all.size());
  for (int s = 0; s + 1 < ns; ++s) {
    const SpeckleWorkspace::Strip& a = ws->strips[s];
    const SpeckleWorkspace::Strip& b = ws->strips[s + 1];
    const int y = a.r1 - 1;
    const std::size_t row = static_cast<std::size_t>(y) * w;
    std::uint8_t* vl = ws->strips[s].links.data() + wpad;
    LinkRow(disp + row, valid + row, w, w, range, vl);
    UniteRows(all.data(), first[s] + a.row_begin[y - a.r0], first[s] + a.row_begin[y - a.r0 + 1],
              first[s + 1] + b.row_begin[0], first[s + 1] + b.row_begin[1], vl);
  }
  // Regions smaller than the window.
  for (std::size_t i = 0; i < all.size(); ++i) {
    const Run& r = all[i];
    if (all[Find(all.data(), static_cast<std::int32_t>(i))].size >= window) continue;
    const std::size_t row = static_cast<std::size_t>(r.y) * w;
    for (int x = r.x0; x < r.x1; ++x) {
      disp[row + x] = std::numeric_limits<float>::quiet_NaN();
      conf[row + x] = 0.0f;
      valid[row + x] = 0;
    }
  }
}

}  // namespace nrslam::detail
