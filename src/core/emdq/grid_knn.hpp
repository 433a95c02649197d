// Internal: all-points k-nearest-neighbour queries on a uniform 2D bucket grid (host only), for the
// EMDQ neighbour graph. Points are bucketed on their two widest axes (so a 3D surface seen by a camera
// still fills the grid); distances are full 2D/3D. A query scans the block of cells around its cell,
// grown ring by ring until the k-th candidate is provably closer than anything outside the block.
// The result is the k smallest keys (float(d2) bits, id): the same set as KdTree::KnnUnordered.
#pragma once

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "emdq_kernels.hpp"

namespace nrslam::emdq_detail {

class GridKnn {
 public:
  // `pts` must outlive the grid. `k` is the neighbour count the cell size is tuned for.
  void Build(const kernels::emdq::V3* pts, std::size_t n, int dims, int k) {
    pts_ = pts;
    dims_ = dims;
    n_ = static_cast<std::int32_t>(n);
    if (n == 0) return;
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    for (std::size_t i = 0; i < n; ++i) {
      const double c[3] = {pts[i].x, pts[i].y, pts[i].z};
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], c[a]);
        hi[a] = std::max(hi[a], c[a]);
      }
    }
    // The two widest axes.
    int ax[3] = {0, 1, 2};
    const int na = dims == 3 ? 3 : 2;
    std::sort(ax, ax + na, [&](int a, int b) { return hi[a] - lo[a] > hi[b] - lo[b] || (hi[a] - lo[a] == hi[b] - lo[b] && a < b); });
    a0_ = ax[0];
    a1_ = ax[1];
    lo0_ = lo[a0_];
    lo1_ = lo[a1_];
    const double e0 = hi[a0_] - lo0_;
    const double e1 = std::max(hi[a1_] - lo1_, 1e-3 * e0);
    // Cell side: a disc of that radius holds about k points at the mean density.
    // Cell side: kCellFactor x the radius of a disc holding about k points at the mean density.
    double c = e0 > 0 ? kCellFactor * std::sqrt(e0 * e1 * std::max(k, 1) / (3.14159265358979 * static_cast<double>(n))) : 1.0;
    if (!(c > 0) || !std::isfinite(c)) c = 1.0;
    nx_ = std::clamp(static_cast<int>(e0 / c) + 1, 1, 1 << 12);
    ny_ = std::clamp(static_cast<int>(e1 / c) + 1, 1, 1 << 12);
    cell_ = c;
    inv_cell_ = 1.0 / c;
    const std::size_t cells = static_cast<std::size_t>(nx_) * ny_;
    start_.assign(cells + 1, 0);
    std::vector<std::int32_t> cell_of(n);
    for (std::size_t i = 0; i < n; ++i) {
      cell_of[i] = CellIndex(pts[i]);
      ++start_[cell_of[i] + 1];
    }
    for (std::size_t k2 = 0; k2 < cells; ++k2) start_[k2 + 1] += start_[k2];
    // Summed-area table of the cell counts: the count of any block in O(1).
    sat_.assign(static_cast<std::size_t>(nx_ + 1) * (ny_ + 1), 0);
    for (int y = 0; y < ny_; ++y)
      for (int x = 0; x < nx_; ++x) {
        const std::size_t c0 = static_cast<std::size_t>(y) * nx_ + x;
        sat_[(y + 1) * static_cast<std::size_t>(nx_ + 1) + x + 1] = start_[c0 + 1] - start_[c0] +
                                                                     sat_[y * static_cast<std::size_t>(nx_ + 1) + x + 1] +
                                                                     sat_[(y + 1) * static_cast<std::size_t>(nx_ + 1) + x] -
                                                                     sat_[y * static_cast<std::size_t>(nx_ + 1) + x];
      }
    std::vector<std::int32_t> fill(start_.begin(), start_.end() - 1);
    ids_.resize(n);
    sorted_.resize(n);
    for (std::size_t i = 0; i < n; ++i) {  // stable: ids ascending within a cell
      const std::int32_t slot = fill[cell_of[i]]++;
      ids_[slot] = static_cast<std::int32_t>(i);
      sorted_[slot] = pts[i];
    }
  }

  // The k nearest points to q (unordered; ties within float rounding broken by index): ids and exact
  // double squared distances. Returns min(k, n). `keys` is per caller scratch.
  // Candidates are gathered ring by ring; once the block holds k points provably closer than anything
  // outside it, the k smallest keys are found with a histogram of their distances over [0, bound)
  // (the bins below the k-th key's bin are taken whole, only its bin is ordered by key) and written
  // in scan order (rings outward, cells row by row, ids ascending within a cell): deterministic.
  int KnnUnordered(const kernels::emdq::V3& q, int k, std::int32_t* ids, double* d2, std::vector<std::uint64_t>& keys) const {
    if (n_ == 0 || k <= 0) return 0;
    k = std::min(k, static_cast<int>(n_));
    // keys: n_ candidate keys, n_ exact squared distances (double bits), then n_ bytes of bin numbers.
    const std::size_t need_words = 2 * static_cast<std::size_t>(n_) + (static_cast<std::size_t>(n_) + 7) / 8;
    if (keys.size() < need_words) keys.resize(need_words);
    std::uint64_t* kb = keys.data();
    std::uint64_t* db = kb + n_;
    std::uint8_t* bn = reinterpret_cast<std::uint8_t*>(kb + 2 * static_cast<std::size_t>(n_));
    int nk = 0;
    const double q0 = Axis(q, a0_), q1 = Axis(q, a1_);
    const int cx = std::clamp(static_cast<int>(std::floor((q0 - lo0_) * inv_cell_)), 0, nx_ - 1);
    const int cy = std::clamp(static_cast<int>(std::floor((q1 - lo1_) * inv_cell_)), 0, ny_ - 1);
    const int rmax = std::max({cx, nx_ - 1 - cx, cy, ny_ - 1 - cy});
    // Bins of [0, top) over the keys, top = the proven bound (or above every key once the block
    // covers the grid). A key is "in" when its bin is < kBins: then f < top (inv_w is inflated by
    // 1e-9, so rounding never puts a key >= top in a bin), i.e. it is closer than any point outside
    // the block, and the k smallest in-keys are the k nearest.
    int hist[kBins + 1];
    // First block: the smallest ring whose (clipped) block holds kFirstBlock * k points, all of it
    // scanned at once (row by row); then ring by ring until the k nearest are proven.
    const int want = static_cast<int>(kFirstBlock * k);
    int r0 = 0;
    while (r0 < rmax && BlockCount(cx - r0, cx + r0, cy - r0, cy + r0) < want) ++r0;
    for (int y = std::max(cy - r0, 0); y <= std::min(cy + r0, ny_ - 1); ++y) {
      const std::size_t row = static_cast<std::size_t>(y) * nx_;
      nk = Scan(start_[row + std::max(cx - r0, 0)], start_[row + std::min(cx + r0, nx_ - 1) + 1], q, kb, db, nk);
    }
    for (int r = r0;; ++r) {
      // Cells of ring r (Chebyshev distance r from the query's cell), clipped to the grid.
      const int x0 = cx - r, x1 = cx + r, y0 = cy - r, y1 = cy + r;
      for (int y = std::max(y0, 0); y <= std::min(y1, ny_ - 1) && r > r0; ++y) {
        const std::size_t row = static_cast<std::size_t>(y) * nx_;
        if (y == y0 || y == y1) {
          // The row's cells are contiguous in the bucket arrays.
          nk = Scan(start_[row + std::max(x0, 0)], start_[row + std::min(x1, nx_ - 1) + 1], q, kb, db, nk);
        } else {
          if (x0 >= 0) nk = Scan(start_[row + x0], start_[row + x0 + 1], q, kb, db, nk);
          if (x1 < nx_ && x1 != x0) nk = Scan(start_[row + x1], start_[row + x1 + 1], q, kb, db, nk);
        }
      }
      double top;
      if (r >= rmax) {  // the block covers the grid: every point is a candidate
        top = 0;
        for (int t = 0; t < nk; ++t) top = std::max(top, KeyDist(kb[t]));
        top = top > 0 ? top * (1.0 + 1e-6) : 1.0;
      } else {
        if (nk < k) continue;
        // Lower bound on the distance of any point outside the block (sides at the grid edge hold none).
        double bd = std::numeric_limits<double>::infinity();
        if (x0 > 0) bd = std::min(bd, q0 - (lo0_ + x0 * cell_));
        if (x1 < nx_ - 1) bd = std::min(bd, lo0_ + (x1 + 1) * cell_ - q0);
        if (y0 > 0) bd = std::min(bd, q1 - (lo1_ + y0 * cell_));
        if (y1 < ny_ - 1) bd = std::min(bd, lo1_ + (y1 + 1) * cell_ - q1);
        if (!(bd > 0)) continue;
        // Strict with a margin far above float rounding: no outside point can tie with an in-key.
        top = bd * bd * (1.0 - 1e-6);
      }
      const double inv_w = kBins / top * (1.0 + 1e-9);
      std::fill(hist, hist + kBins + 1, 0);
      for (int t = 0; t < nk; ++t) bn[t] = BinOf(kb[t], inv_w);
      // Two interleaved histograms: consecutive candidates often share a bin.
      int hist2[kBins + 1];
      std::fill(hist2, hist2 + kBins + 1, 0);
      int t = 0;
      for (; t + 1 < nk; t += 2) {
        ++hist[bn[t]];
        ++hist2[bn[t + 1]];
      }
      if (t < nk) ++hist[bn[t]];
      for (int h = 0; h <= kBins; ++h) hist[h] += hist2[h];
      if (nk - hist[kBins] >= k || r >= rmax) break;
    }
    int b = 0, below = 0;
    while (below + hist[b] < k) below += hist[b++];
    // The (k - below) smallest keys of bin b; everything in a lower bin is kept.
    const int need = k - below;
    std::uint64_t kth = 0;
    if (need == hist[b]) {
      kth = ~std::uint64_t{0};  // the whole bin
    } else {
      std::uint64_t edge[kEdgeMax];
      std::vector<std::uint64_t> edge_big;
      std::uint64_t* eb = edge;
      if (hist[b] > kEdgeMax) {
        edge_big.resize(hist[b]);
        eb = edge_big.data();
      }
      int ne = 0;
      for (int t = 0; t < nk; ++t)
        if (bn[t] == b) eb[ne++] = kb[t];
      std::nth_element(eb, eb + (need - 1), eb + ne);
      kth = eb[need - 1];
    }
    // The kept keys in scan order (branch-free; a slot is overwritten until its key is kept).
    int c = 0;
    for (int t = 0; t < nk; ++t) {
      const std::uint64_t key = kb[t];
      ids[c] = static_cast<std::int32_t>(key & 0xffffffffu);
      d2[c] = std::bit_cast<double>(db[t]);
      c += (bn[t] < b) | ((bn[t] == b) & (key <= kth));
      if (c == k) break;
    }
    return c;
  }

 private:
  // Cell side and first-block size: 0.35 and 1.5 k measured best of 0.25-0.5 and 1.3-1.6 k (N = 500
  // and 5000, 2D and 3D bench sets, with the histogram selection).
  static constexpr double kCellFactor = 0.35;
  static constexpr double kFirstBlock = 1.5;
  static constexpr int kBins = 64;
  static constexpr int kEdgeMax = 64;
  // Points in the cells [x0, x1] x [y0, y1] (clipped to the grid).
  int BlockCount(int x0, int x1, int y0, int y1) const {
    x0 = std::max(x0, 0);
    y0 = std::max(y0, 0);
    x1 = std::min(x1, nx_ - 1) + 1;
    y1 = std::min(y1, ny_ - 1) + 1;
    const std::size_t w = static_cast<std::size_t>(nx_ + 1);
    return sat_[y1 * w + x1] - sat_[y0 * w + x1] - sat_[y1 * w + x0] + sat_[y0 * w + x0];
  }
  static double Axis(const kernels::emdq::V3& p, int a) { return a == 0 ? p.x : (a == 1 ? p.y : p.z); }
  std::int32_t CellIndex(const kernels::emdq::V3& p) const {
    const int x = std::clamp(static_cast<int>(std::floor((Axis(p, a0_) - lo0_) * inv_cell_)), 0, nx_ - 1);
    const int y = std::clamp(static_cast<int>(std::floor((Axis(p, a1_) - lo1_) * inv_cell_)), 0, ny_ - 1);
    return y * nx_ + x;
  }
  static std::uint64_t Key(double d2, std::int32_t id) {
    const float f = static_cast<float>(d2);
    std::uint32_t bits;
    std::memcpy(&bits, &f, sizeof(bits));
    return (static_cast<std::uint64_t>(bits) << 32) | static_cast<std::uint32_t>(id);
  }
  // min(kBins, floor(f * inv_w)) of the key's float distance f, without a branch.
  static std::uint8_t BinOf(std::uint64_t key, double inv_w) {
#if defined(__SSE2__)
    const __m128d v = _mm_min_sd(_mm_mul_sd(_mm_set_sd(KeyDist(key)), _mm_set_sd(inv_w)), _mm_set_sd(kBins));
    return static_cast<std::uint8_t>(_mm_cvttsd_si32(v));
#else
    const double v = KeyDist(key) * inv_w;
    return static_cast<std::uint8_t>(static_cast<int>(v < kBins ? v : kBins));
#endif
  }
  static double KeyDist(std::uint64_t key) {
    const auto bits = static_cast<std::uint32_t>(key >> 32);
    float f;
    std::memcpy(&f, &bits, sizeof(f));
    return f;
  }
  int Scan(std::int32_t begin, std::int32_t end, const kernels::emdq::V3& q, std::uint64_t* keys, std::uint64_t* d2b,
           int nk) const {
    if (dims_ == 3) {
      for (std::int32_t t = begin; t < end; ++t, ++nk) {
        const auto& p = sorted_[t];
        const double dx = p.x - q.x, dy = p.y - q.y, dz = p.z - q.z;
        const double d = dx * dx + dy * dy + dz * dz;
        keys[nk] = Key(d, ids_[t]);
        d2b[nk] = std::bit_cast<std::uint64_t>(d);
      }
    } else {
      for (std::int32_t t = begin; t < end; ++t, ++nk) {
        const auto& p = sorted_[t];
        const double dx = p.x - q.x, dy = p.y - q.y;
        const double d = dx * dx + dy * dy;  // = dx^2 + dy^2 + 0^2 exactly
        keys[nk] = Key(d, ids_[t]);
        d2b[nk] = std::bit_cast<std::uint64_t>(d);
      }
    }
    return nk;
  }

  const kernels::emdq::V3* pts_ = nullptr;
  int dims_ = 2;
  std::int32_t n_ = 0;
  int a0_ = 0, a1_ = 1;
  int nx_ = 1, ny_ = 1;
  double lo0_ = 0, lo1_ = 0, cell_ = 1, inv_cell_ = 1;
  std::vector<std::int32_t> start_, ids_, sat_;
  std::vector<kernels::emdq::V3> sorted_;
};

}  // namespace nrslam::emdq_detail
