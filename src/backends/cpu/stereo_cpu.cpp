// CPU (TBB) backend of the stereo matcher: census, cost volume, SGM path aggregation with
// 8-lane 16-bit vectors (GCC vector extensions: SSE2 on x86-64, NEON on arm64, no -march
// needed), winner-take-all and the left-right check. The per-pixel decisions are the shared
// element functions of kernels/stereo_kernels.hpp, so the CUDA backend computes the same result.
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "backends/cpu/stereo_cpu_fast.hpp"
#include "backends/stereo_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cpu {
namespace {

using kernels::StereoParams;

typedef std::int16_t V8 __attribute__((vector_size(16)));
typedef std::uint8_t V8u8 __attribute__((vector_size(8)));

inline V8 Load(const std::int16_t* p) {
  V8 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
inline void Store(std::int16_t* p, V8 v) { std::memcpy(p, &v, sizeof(v)); }
inline V8 LoadCost(const std::uint8_t* p) {
  V8u8 v;
  std::memcpy(&v, p, sizeof(v));
  return __builtin_convertvector(v, V8);
}
inline V8 Min(V8 a, V8 b) { return a < b ? a : b; }
inline V8 Splat(int v) { return V8{} + static_cast<std::int16_t>(v); }
inline int HMin(V8 v) {
  int m = v[0];
  for (int i = 1; i < 8; ++i) m = std::min<int>(m, v[i]);
  return m;
}

typedef std::uint16_t VU8 __attribute__((vector_size(16)));

// Census strings of one row, 8 pixels at a time: the same bits as kernels::CensusAt (the 62
// comparisons shifted in window order, first at the top), collected in four 16-bit lanes per
// pixel (14 + 16 + 16 + 16 bits) and packed at the end. `c` is the padded-image pointer of
// pixel 0 of the row.
void CensusRow(const std::uint8_t* c, int pitch, int width, std::uint64_t* out) {
  static_assert(kernels::kCensusW * kernels::kCensusH - 1 == 62, "census of 62 bits");
  std::ptrdiff_t offs[62];
  int t = 0;
  for (int dy = -kernels::kPadY; dy <= kernels::kPadY; ++dy)
    for (int dx = -kernels::kPadX; dx <= kernels::kPadX; ++dx)
      if (dx != 0 || dy != 0) offs[t++] = static_cast<std::ptrdiff_t>(dy) * pitch + dx;
  int x = 0;
  for (; x + 8 <= width; x += 8) {
    const std::uint8_t* cx = c + x;
    V8u8 cb;
    std::memcpy(&cb, cx, sizeof(cb));
    const VU8 centre = __builtin_convertvector(cb, VU8);
    auto bit = [&](int i) {
      V8u8 nb;
      std::memcpy(&nb, cx + offs[i], sizeof(nb));
      return reinterpret_cast<VU8>(__builtin_convertvector(nb, VU8) < centre) & 1;  // 1 or 0
    };
    VU8 a0 = {}, a1 = {}, a2 = {}, a3 = {};
    for (int i = 0; i < 14; ++i) a0 = (a0 << 1) | bit(i);
    for (int i = 14; i < 30; ++i) a1 = (a1 << 1) | bit(i);
    for (int i = 30; i < 46; ++i) a2 = (a2 << 1) | bit(i);
    for (int i = 46; i < 62; ++i) a3 = (a3 << 1) | bit(i);
    for (int i = 0; i < 8; ++i)
      out[x + i] = (static_cast<std::uint64_t>(a0[i]) << 48) | (static_cast<std::uint64_t>(a1[i]) << 32) |
                   (static_cast<std::uint64_t>(a2[i]) << 16) | a3[i];
  }
  for (; x < width; ++x) out[x] = kernels::CensusAt(c + x, pitch);
}

// Flags of one row, the same as kernels::PixelFlags: saturation per pixel, the texture sum
// (|horizontal grey differences| in the census window) from per-column sums slid along the row.
// `c`, `r` are the padded-image pointers of pixel 0 of the row; `colsum` has width + 8 entries.
void FlagsRow(const std::uint8_t* c, const std::uint8_t* r, int pitch, int width, int saturation,
              int texture_min_sum, int* colsum, std::uint8_t* out) {
  for (int x = 0; x < width; ++x) {
    std::uint8_t f = 0;
    if (kernels::SaturatedAt(c + x, pitch, saturation)) f |= kernels::kFlagSaturated;
    if (kernels::SaturatedAt(r + x, pitch, saturation)) f |= kernels::kFlagRightSaturated;
    out[x] = f;
  }
  if (texture_min_sum <= 0) return;
  // colsum[j] = sum over dy of |I(y + dy, j - kPadX) - I(y + dy, j - kPadX + 1)|, j in [0, width + 7).
  const int ncols = width + 2 * kernels::kPadX - 1;
  for (int j = 0; j < ncols; ++j) colsum[j] = 0;
  for (int dy = -kernels::kPadY; dy <= kernels::kPadY; ++dy) {
    const std::uint8_t* row = c + static_cast<std::ptrdiff_t>(dy) * pitch - kernels::kPadX;
    for (int j = 0; j < ncols; ++j) {
      const int a = row[j], b = row[j + 1];
      colsum[j] += a > b ? a - b : b - a;
    }
  }
  // Pixel x uses columns dx in [-kPadX, kPadX): j = x + dx + kPadX in [x, x + 2 kPadX).
  int sum = 0;
  for (int j = 0; j < 2 * kernels::kPadX; ++j) sum += colsum[j];
  for (int x = 0; x < width; ++x) {
    if (sum < texture_min_sum) out[x] |= kernels::kFlagTexturePoor;
    if (x + 1 < width) sum += colsum[x + 2 * kernels::kPadX] - colsum[x];
  }
}

// One row of matching costs. On x86-64 cloned for CPUs with POPCNT (picked at load time) and
// without.
#if defined(__x86_64__) && defined(__GNUC__)
#define NRSLAM_POPCNT_CLONES __attribute__((target_clones("popcnt", "default")))
#else
#define NRSLAM_POPCNT_CLONES
#endif
NRSLAM_POPCNT_CLONES void CostRow(const std::uint64_t* cl, const std::uint64_t* cr,
                                                                   const StereoParams& p, std::uint8_t* out) {
  const int w = p.width;
  for (int x = 0; x < w; ++x) {
    std::uint8_t* c = out + static_cast<std::size_t>(x) * p.dstride;
    const std::uint64_t l = cl[x];
    // Indices k with a right pixel xr = x - min_disp - k inside the image.
    const int k_lo = std::clamp(x - p.min_disp - (w - 1), 0, p.num_disp);
    const int k_hi = std::clamp(x - p.min_disp + 1, k_lo, p.num_disp);  // exclusive
    for (int k = 0; k < k_lo; ++k) c[k] = kernels::kMaxCensusCost;
    const int xr0 = x - p.min_disp;
    for (int k = k_lo; k < k_hi; ++k) c[k] = static_cast<std::uint8_t>(__builtin_popcountll(l ^ cr[xr0 - k]));
    for (int k = k_hi; k < p.dstride; ++k) c[k] = kernels::kMaxCensusCost;
  }
}

// One SGM step at one pixel: cur[1 + k] = C(k) + min(prev[1 + k], prev[k] + P1, prev[2 + k] + P1,
// min(prev) + P2) - min(prev), or C(k) at a path start; adds (or, when `first`, writes) the
// result into the aggregated costs `s`. prev/cur carry kPathBig sentinels at [0] and
// [dstride + 1]. Returns min(cur).
inline int Step(const std::uint8_t* c, const std::int16_t* prev, int prev_min, int p2, bool start, std::int16_t* cur,
                std::int16_t* s, bool first, int nchunks, const V8* pad_big, const V8* pad_zero, V8 p1v) {
  V8 vmin = Splat(kernels::kPathBig);
  if (start) {
    for (int ch = 0; ch < nchunks; ++ch) {
      const V8 lr_store = LoadCost(c + ch * 8) & pad_zero[ch];
      const V8 lr = lr_store | pad_big[ch];
      Store(cur + 1 + ch * 8, lr);
      vmin = Min(vmin, lr);
      Store(s + ch * 8, first ? lr_store : Load(s + ch * 8) + lr_store);
    }
  } else {
    const V8 jump = Splat(prev_min + p2);
    const V8 pm = Splat(prev_min);
    for (int ch = 0; ch < nchunks; ++ch) {
      const V8 a = Load(prev + 1 + ch * 8);
      const V8 b = Load(prev + ch * 8);
      const V8 d = Load(prev + 2 + ch * 8);
      const V8 t = Min(Min(a, Min(b, d) + p1v), jump);
      const V8 lr_store = (LoadCost(c + ch * 8) + t - pm) & pad_zero[ch];
      const V8 lr = lr_store | pad_big[ch];
      Store(cur + 1 + ch * 8, lr);
      vmin = Min(vmin, lr);
      Store(s + ch * 8, first ? lr_store : Load(s + ch * 8) + lr_store);
    }
  }
  return HMin(vmin);
}

inline int Intensity(const StereoParams& p, const std::uint8_t* left_padded, int x, int y) {
  return left_padded[static_cast<std::size_t>(y + kernels::kPadY) * p.pitch + x + kernels::kPadX];
}

// Aggregates one horizontal path line (row y) in direction dx.
void AggregateRow(const StereoParams& p, const std::uint8_t* left_padded, const std::uint8_t* cost,
                  std::uint16_t* agg, int y, int dx, bool first, std::int16_t* prev, std::int16_t* cur,
                  const V8* pad_big, const V8* pad_zero) {
  const int nchunks = p.dstride / 8;
  const std::size_t dstride = static_cast<std::size_t>(p.dstride);
  prev[0] = prev[p.dstride + 1] = cur[0] = cur[p.dstride + 1] = kernels::kPathBig;
  const V8 p1v = Splat(p.p1);
  int prev_min = 0, prev_intensity = 0;
  const int x0 = dx > 0 ? 0 : p.width - 1;
  for (int x = x0; x >= 0 && x < p.width; x += dx) {
    const std::size_t pix = static_cast<std::size_t>(y) * p.width + x;
    const int intensity = Intensity(p, left_padded, x, y);
    const int p2 = kernels::EdgeP2(p.p1, p.p2, p.p2_gamma, intensity, prev_intensity);
    prev_min = Step(cost + pix * dstride, prev, prev_min, p2, x == x0, cur,
                    reinterpret_cast<std::int16_t*>(agg + pix * dstride), first, nchunks, pad_big, pad_zero, p1v);
    prev_intensity = intensity;
    std::swap(prev, cur);
  }
}

// Row state of one vertical or diagonal direction during a sweep.
struct SweepDir {
  int dx = 0, dy = 0;
  std::vector<std::int16_t> prev, cur;  // width x (dstride + 2), sentinels kPathBig
  std::vector<int> prev_min, cur_min;   // width
};

// Sweeps the rows top-down (dy = 1) or bottom-up (dy = -1) for the given directions (all with
// that dy); pixels of a row run in parallel, each reading the previous row's path costs.
void Sweep(const StereoParams& p, const std::uint8_t* left_padded, const std::uint8_t* cost, std::uint16_t* agg,
           std::vector<SweepDir>& dirs, int dy, const V8* pad_big, const V8* pad_zero) {
  const int nchunks = p.dstride / 8;
  const std::size_t slot = static_cast<std::size_t>(p.dstride) + 2;
  const std::size_t dstride = static_cast<std::size_t>(p.dstride);
  for (auto& d : dirs) {
    d.prev.assign(slot * p.width, static_cast<std::int16_t>(kernels::kPathBig));
    d.cur.assign(slot * p.width, static_cast<std::int16_t>(kernels::kPathBig));
    d.prev_min.assign(p.width, 0);
    d.cur_min.assign(p.width, 0);
  }
  const V8 p1v = Splat(p.p1);
  const int y0 = dy > 0 ? 0 : p.height - 1;
  for (int y = y0; y >= 0 && y < p.height; y += dy) {
    tbb::parallel_for(tbb::blocked_range<int>(0, p.width, 32), [&](const auto& r) {
      for (int x = r.begin(); x < r.end(); ++x) {
        const std::size_t pix = static_cast<std::size_t>(y) * p.width + x;
        const int intensity = Intensity(p, left_padded, x, y);
        const std::uint8_t* c = cost + pix * dstride;
        std::int16_t* s = reinterpret_cast<std::int16_t*>(agg + pix * dstride);
        for (auto& d : dirs) {
          const int px = x - d.dx;
          const bool start = y == y0 || px < 0 || px >= p.width;
          const int p2 = start ? p.p2
                               : kernels::EdgeP2(p.p1, p.p2, p.p2_gamma, intensity,
                                                 Intensity(p, left_padded, px, y - dy));
          const std::int16_t* prev = start ? d.prev.data() : d.prev.data() + px * slot;
          d.cur_min[x] = Step(c, prev, start ? 0 : d.prev_min[px], p2, start, d.cur.data() + x * slot, s, false,
                              nchunks, pad_big, pad_zero, p1v);
        }
      }
    });
    for (auto& d : dirs) {
      std::swap(d.prev, d.cur);
      std::swap(d.prev_min, d.cur_min);
    }
  }
}

// Vertical paths only (4-path aggregation): columns are independent, so strips of columns run
// in parallel, each sweeping all rows top-down and then bottom-up with its path state in cache.
// One parallel loop in all instead of one per row (no per-row synchronisation).
void SweepVerticalStrips(const StereoParams& p, const std::uint8_t* left_padded, const std::uint8_t* cost,
                         std::uint16_t* agg, const V8* pad_big, const V8* pad_zero) {
  constexpr int kStrip = 16;
  const int nchunks = p.dstride / 8;
  const std::size_t slot = static_cast<std::size_t>(p.dstride) + 2;
  const std::size_t dstride = static_cast<std::size_t>(p.dstride);
  const int nstrips = (p.width + kStrip - 1) / kStrip;
  const V8 p1v = Splat(p.p1);
  tbb::parallel_for(tbb::blocked_range<int>(0, nstrips, 1), [&](const auto& r) {
    std::vector<std::int16_t> prev(slot * kStrip, static_cast<std::int16_t>(kernels::kPathBig));
    std::vector<std::int16_t> cur(slot * kStrip, static_cast<std::int16_t>(kernels::kPathBig));
    int prev_min[kStrip] = {}, cur_min[kStrip] = {};
    for (int strip = r.begin(); strip < r.end(); ++strip) {
      const int xa = strip * kStrip, xb = std::min(p.width, xa + kStrip);
      for (int dy : {1, -1}) {
        const int y0 = dy > 0 ? 0 : p.height - 1;
        for (int y = y0; y >= 0 && y < p.height; y += dy) {
          const bool start = y == y0;
          for (int x = xa; x < xb; ++x) {
            const int i = x - xa;
            const std::size_t pix = static_cast<std::size_t>(y) * p.width + x;
            const int p2 = start ? p.p2
                                 : kernels::EdgeP2(p.p1, p.p2, p.p2_gamma, Intensity(p, left_padded, x, y),
                                                   Intensity(p, left_padded, x, y - dy));
            cur_min[i] = Step(cost + pix * dstride, prev.data() + i * slot, start ? 0 : prev_min[i], p2, start,
                              cur.data() + i * slot, reinterpret_cast<std::int16_t*>(agg + pix * dstride), false,
                              nchunks, pad_big, pad_zero, p1v);
          }
          std::swap(prev, cur);
          std::swap(prev_min, cur_min);
        }
      }
    }
  });
}

}  // namespace

void StereoFlagsRow(const std::uint8_t* c, const std::uint8_t* r, int pitch, int width, int saturation,
                    int texture_min_sum, int* colsum, std::uint8_t* out) {
  FlagsRow(c, r, pitch, width, saturation, texture_min_sum, colsum, out);
}

Status ComputeStereo(const Context& ctx, const StereoParams& p, int num_paths, const StereoFrame& f,
                     StereoWorkspace* ws) {
  // The fast kernel (4 paths, 8-bit path costs) where it is exact, else the reference below.
  if (const StereoCpuKernel k = SelectStereoCpuKernel(p, num_paths); k != StereoCpuKernel::kReference)
    return ComputeStereoFast(ctx, p, f, ws, k);
  const std::size_t npix = static_cast<std::size_t>(p.width) * p.height;
  const std::size_t nvol = npix * p.dstride;
  NRSLAM_RETURN_IF_ERROR(ws->census_left.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->census_right.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->flags.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->cost.Resize(nvol));
  NRSLAM_RETURN_IF_ERROR(ws->aggregated.Resize(nvol));
  NRSLAM_RETURN_IF_ERROR(ws->right_disp.Resize(npix));
  std::uint64_t* cl = ws->census_left.data();
  std::uint64_t* cr = ws->census_right.data();
  std::uint8_t* flags = ws->flags.data();
  std::uint8_t* cost = ws->cost.data();
  std::uint16_t* agg = ws->aggregated.data();
  std::int16_t* rdisp = ws->right_disp.data();

  // Lane masks of the last chunk: lanes k >= num_disp are padding.
  const int nchunks = p.dstride / 8;
  std::vector<V8> pad_big(nchunks), pad_zero(nchunks);
  for (int ch = 0; ch < nchunks; ++ch)
    for (int i = 0; i < 8; ++i) {
      const bool pad = ch * 8 + i >= p.num_disp;
      pad_big[ch][i] = pad ? kernels::kPathBig : 0;
      pad_zero[ch][i] = pad ? 0 : static_cast<std::int16_t>(-1);
    }

  ctx.impl().Run([&] {
    // 1. Census of both images, flags of the left one.
    tbb::parallel_for(tbb::blocked_range<int>(0, p.height, 8), [&](const auto& r) {
      std::vector<int> colsum(p.width + 2 * kernels::kPadX);
      for (int y = r.begin(); y < r.end(); ++y) {
        const std::size_t off = static_cast<std::size_t>(y + kernels::kPadY) * p.pitch + kernels::kPadX;
        const std::size_t row = static_cast<std::size_t>(y) * p.width;
        CensusRow(f.left_padded + off, p.pitch, p.width, cl + row);
        CensusRow(f.right_padded + off, p.pitch, p.width, cr + row);
        FlagsRow(f.left_padded + off, f.right_padded + off, p.pitch, p.width, p.saturation, p.texture_min_sum,
                 colsum.data(), flags + row);
      }
    });
    // 2./3. Per row (rows in parallel): the row of matching costs, then its horizontal paths
    //    while the row is in cache (left-to-right writes the aggregated volume, right-to-left
    //    adds); then a top-down and a bottom-up sweep over the rows for the
    //    vertical and diagonal paths, so each row of the volume is visited three times in all.
    tbb::parallel_for(tbb::blocked_range<int>(0, p.height, 2), [&](const auto& r) {
      std::vector<std::int16_t> bufs(2 * (p.dstride + 2));
      for (int y = r.begin(); y < r.end(); ++y) {
        const std::size_t row = static_cast<std::size_t>(y) * p.width;
        CostRow(cl + row, cr + row, p, cost + row * p.dstride);
        AggregateRow(p, f.left_padded, cost, agg, y, 1, true, bufs.data(), bufs.data() + p.dstride + 2,
                     pad_big.data(), pad_zero.data());
        AggregateRow(p, f.left_padded, cost, agg, y, -1, false, bufs.data(), bufs.data() + p.dstride + 2,
                     pad_big.data(), pad_zero.data());
      }
    });
    if (num_paths == 4) SweepVerticalStrips(p, f.left_padded, cost, agg, pad_big.data(), pad_zero.data());
    for (int dy : {1, -1}) {
      if (num_paths == 4) break;
      std::vector<SweepDir> dirs;
      for (int dir = 2; dir < num_paths; ++dir) {
        int ddx, ddy;
        kernels::PathDirection(dir, &ddx, &ddy);
        if (ddy != dy) continue;
        dirs.emplace_back();
        dirs.back().dx = ddx;
        dirs.back().dy = ddy;
      }
      Sweep(p, f.left_padded, cost, agg, dirs, dy, pad_big.data(), pad_zero.data());
    }
    // 4. Per row: left winner-take-all (vectorised minimum search) and, in the same sweep over
    //    the volume, the right-view disparities (first minimum over k, as kernels::WtaRight).
    tbb::parallel_for(tbb::blocked_range<int>(0, p.height, 2), [&](const auto& r) {
      // Right-view minima indexed j = (width - 1) - xr, so that the disparities of one left
      // pixel map to consecutive j and can be compared 8 at a time.
      std::vector<std::int16_t> rcost(p.width + 8), rk(p.width + 8);
      std::vector<kernels::WtaResult> wta(p.width);
      const V8 kBigV = Splat(0x7FFF);
      const V8 lane_idx = {0, 1, 2, 3, 4, 5, 6, 7};
      for (int y = r.begin(); y < r.end(); ++y) {
        const std::size_t row = static_cast<std::size_t>(y) * p.width;
        std::int16_t* rrow = rdisp + row;
        std::fill(rcost.begin(), rcost.end(), static_cast<std::int16_t>(0x7FFF));
        std::fill(rk.begin(), rk.end(), static_cast<std::int16_t>(-1));
        for (int x = 0; x < p.width; ++x) {
          const std::uint16_t* s = agg + (row + x) * p.dstride;
          const std::int16_t* ss = reinterpret_cast<const std::int16_t*>(s);
          // Minimum value (padding lanes excluded), its first index, then the minimum more
          // than one index away.
          V8 vm = kBigV;
          for (int ch = 0; ch < nchunks; ++ch) vm = Min(vm, (Load(ss + ch * 8) & pad_zero[ch]) | (kBigV & ~pad_zero[ch]));
          const int c1 = HMin(vm);
          // First index of c1: the first chunk holding it (8 lanes compared at once), then its lane.
          int best = 0;
          {
            const V8 target = Splat(c1);
            for (int ch = 0; ch < nchunks; ++ch) {
              const V8 eq = Load(ss + ch * 8) == target;
              std::uint64_t half[2];
              std::memcpy(half, &eq, sizeof(half));
              if ((half[0] | half[1]) != 0) {
                best = ch * 8;
                break;
              }
            }
            while (s[best] != c1) ++best;
          }
          const V8 lo = Splat(best - 1), hi = Splat(best + 1);
          V8 vm2 = kBigV;
          for (int ch = 0; ch < nchunks; ++ch) {
            const V8 idx = lane_idx + static_cast<std::int16_t>(ch * 8);
            const V8 excluded = ((idx >= lo) & (idx <= hi)) | ~pad_zero[ch];
            vm2 = Min(vm2, (Load(ss + ch * 8) & ~excluded) | (kBigV & excluded));
          }
          const int m2 = HMin(vm2);
          const int c2 = m2 == 0x7FFF ? 0x7FFFFFFF : m2;
          wta[x] = kernels::WtaFromBest(s, best, c1, c2, p);
          // Right view: left pixel x at index k matches right pixel xr = x - min_disparity - k.
          const int k_lo = std::max(0, x - p.min_disp - (p.width - 1));
          const int k_hi = std::min(p.num_disp - 1, x - p.min_disp);
          const int j0 = (p.width - 1) - x + p.min_disp;  // j = j0 + k
          int k = k_lo;
          for (; k + 7 <= k_hi; k += 8) {
            const V8 c = Load(ss + k);
            const V8 cur = Load(rcost.data() + j0 + k);
            const V8 upd = c < cur;
            Store(rcost.data() + j0 + k, (c & upd) | (cur & ~upd));
            const V8 kv = lane_idx + static_cast<std::int16_t>(k);
            Store(rk.data() + j0 + k, (kv & upd) | (Load(rk.data() + j0 + k) & ~upd));
          }
          for (; k <= k_hi; ++k) {
            if (ss[k] < rcost[j0 + k]) {
              rcost[j0 + k] = ss[k];
              rk[j0 + k] = static_cast<std::int16_t>(k);
            }
          }
        }
        for (int xr = 0; xr < p.width; ++xr) rrow[xr] = rk[(p.width - 1) - xr];
        for (int x = 0; x < p.width; ++x) {
          const std::size_t i = row + x;
          const bool ok = kernels::FinalizePixel(wta[x], x, flags + row, rrow, p);
          f.out_disparity[i] = ok ? wta[x].disparity : std::numeric_limits<float>::quiet_NaN();
          f.out_confidence[i] = ok ? wta[x].confidence : 0.0f;
          f.out_valid[i] = ok ? 255 : 0;
        }
      }
    });
  });
  return Status::Ok();
}

}  // namespace nrslam::backends::cpu
