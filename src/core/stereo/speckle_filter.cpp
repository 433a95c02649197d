// Host speckle filter (see speckle_filter.hpp): flood fill per strip of rows in parallel, then a
// union-find over the region pieces that touch a strip border.
#include "stereo/speckle_filter.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <limits>
#include <numeric>

#include "context_impl.hpp"
#include "kernels/stereo_kernels.hpp"

namespace nrslam::detail {

namespace {

using Strip = SpeckleWorkspace::Strip;

void Invalidate(const std::int32_t* idx, std::size_t n, float* disp, float* conf, std::uint8_t* valid) {
  for (std::size_t k = 0; k < n; ++k) {
    const std::int32_t i = idx[k];
    disp[i] = std::numeric_limits<float>::quiet_NaN();
    conf[i] = 0.0f;
    valid[i] = 0;
  }
}

// Flood fill of the strip: labels base + 1, base + 2, ... (base = first pixel index of the
// strip). Regions that do not touch a shared strip border are final (invalidated here when small);
// the others are kept as pieces for the merge.
void FillStrip(Strip& st, float* disp, float* conf, std::uint8_t* valid, std::int32_t* label, int w, int h,
               int window, float range) {
  const std::int32_t base = st.r0 * w, end = st.r1 * w;
  const bool has_up = st.r0 > 0, has_down = st.r1 < h;
  std::fill(label + base, label + end, 0);
  st.pieces.clear();
  st.piece_of.assign(1, -1);
  st.deferred.clear();
  std::int32_t next = 0;
  std::vector<std::int32_t>& stack = st.stack;
  std::vector<std::int32_t>& members = st.members;
  for (int y = st.r0; y < st.r1; ++y) {
    for (int sx = 0; sx < w; ++sx) {
      const std::int32_t s = y * w + sx;
      if (!valid[s] || label[s] != 0) continue;
      ++next;
      const std::int32_t lab = base + next;
      members.clear();
      stack.clear();
      stack.push_back(s);
      stack.push_back(sx);
      label[s] = lab;
      bool touches = false;
      while (!stack.empty()) {
        const std::int32_t x = stack.back();
        stack.pop_back();
        const std::int32_t i = stack.back();
        stack.pop_back();
        members.push_back(i);
        const float d = disp[i];
        if ((has_up && i < base + w) || (has_down && i >= end - w)) touches = true;
        auto visit = [&](std::int32_t j, std::int32_t xj) {
          if (valid[j] && label[j] == 0 && kernels::SpeckleLinked(d, disp[j], range)) {
            label[j] = lab;
            stack.push_back(j);
            stack.push_back(xj);
          }
        };
        if (x > 0) visit(i - 1, x - 1);
        if (x + 1 < w) visit(i + 1, x + 1);
        if (i - w >= base) visit(i - w, x);
        if (i + w < end) visit(i + w, x);
      }
      const std::int32_t size = static_cast<std::int32_t>(members.size());
      if (!touches) {
        if (size < window) Invalidate(members.data(), members.size(), disp, conf, valid);
        st.piece_of.push_back(-1);
        continue;
      }
      Strip::Piece piece{size, -1};
      if (size < window) {
        piece.mem_begin = static_cast<std::int32_t>(st.deferred.size());
        st.deferred.insert(st.deferred.end(), members.begin(), members.end());
      }
      st.piece_of.push_back(static_cast<std::int32_t>(st.pieces.size()));
      st.pieces.push_back(piece);
    }
  }
}

std::int32_t Find(std::vector<std::int32_t>& parent, std::int32_t a) {
  while (parent[a] != a) {
    parent[a] = parent[parent[a]];
    a = parent[a];
  }
  return a;
}

}  // namespace

void SpeckleFilter(const Context& ctx, float* disp, float* conf, std::uint8_t* valid, int w, int h, int window,
                   float range, SpeckleWorkspace* ws, int strips) {
  if (window <= 0 || w <= 0 || h <= 0) return;
  const std::size_t n = static_cast<std::size_t>(w) * h;
  if (ws->label.size() < n) ws->label.resize(n);
  std::int32_t* label = ws->label.data();
  int ns = strips;
  if (ns <= 0) {
    ctx.impl().Run([&] { ns = tbb::this_task_arena::max_concurrency(); });
    ns = std::min(ns, h / 16);
  }
  ns = std::clamp(ns, 1, h);
  if (static_cast<int>(ws->strips.size()) < ns) ws->strips.resize(ns);
  for (int s = 0; s < ns; ++s) {
    ws->strips[s].r0 = static_cast<int>(static_cast<long long>(h) * s / ns);
    ws->strips[s].r1 = static_cast<int>(static_cast<long long>(h) * (s + 1) / ns);
  }
  auto fill = [&](int s) { FillStrip(ws->strips[s], disp, conf, valid, label, w, h, window, range); };
  if (ns == 1) {
    fill(0);
    return;
  }
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, ns, 1), [&](const tbb::blocked_range<int>& r) {
      for (int s = r.begin(); s < r.end(); ++s) fill(s);
    });
  });
  // Union-find over the pieces of all strips, linked across each strip border.
  std::vector<std::int32_t> first(ns + 1, 0);
  for (int s = 0; s < ns; ++s) first[s + 1] = first[s] + static_cast<std::int32_t>(ws->strips[s].pieces.size());
  std::vector<std::int32_t> parent(first[ns]);
  std::iota(parent.begin(), parent.end(), 0);
  auto piece = [&](int s, std::int32_t i) {
    const Strip& st = ws->strips[s];
    return first[s] + st.piece_of[label[i] - st.r0 * w];
  };
  for (int s = 0; s + 1 < ns; ++s) {
    const std::int32_t row = (ws->strips[s].r1 - 1) * w;
    for (int x = 0; x < w; ++x) {
      const std::int32_t i = row + x, j = i + w;
      if (!valid[i] || !valid[j] || !kernels::SpeckleLinked(disp[i], disp[j], range)) continue;
      const std::int32_t a = Find(parent, piece(s, i)), b = Find(parent, piece(s + 1, j));
      if (a != b) parent[std::max(a, b)] = std::min(a, b);
    }
  }
  std::vector<std::int64_t> total(first[ns], 0);
  for (int s = 0; s < ns; ++s)
    for (std::size_t p = 0; p < ws->strips[s].pieces.size(); ++p)
      total[Find(parent, first[s] + static_cast<std::int32_t>(p))] += ws->strips[s].pieces[p].size;
  for (int s = 0; s < ns; ++s) {
    const Strip& st = ws->strips[s];
    for (std::size_t p = 0; p < st.pieces.size(); ++p) {
      const Strip::Piece& pc = st.pieces[p];
      if (pc.mem_begin < 0 || total[Find(parent, first[s] + static_cast<std::int32_t>(p))] >= window) continue;
      Invalidate(st.deferred.data() + pc.mem_begin, static_cast<std::size_t>(pc.size), disp, conf, valid);
    }
  }
}

}  // namespace nrslam::detail
