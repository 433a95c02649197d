// CPU backend of the native ORB front end (TBB in the context's arena): pyramid, smoothing and
// FAST scores per row, candidates per row (concatenated in row order), one sort of the candidate
// keys, the per-cell selection, and orientation + descriptor per keypoint. The element functions
// are the ones the CUDA backend runs (kernels/orb_kernels.hpp).
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_sort.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "backends/native_orb_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::orb::cpu {
namespace {

namespace ko = kernels::orb;

struct CpuWorkspace : Workspace {
  std::vector<std::uint8_t> pyr, smooth;
  std::vector<std::uint16_t> score;
  std::vector<int> hsum;
  std::vector<std::vector<std::uint64_t>> row_keys;
  std::vector<std::uint64_t> keys;
};

// ko::FastScore for pixels [x0, x1) of row y, written branch-free and unrolled so that the loop
// vectorises; the same integers (the CUDA backend calls FastScore itself).
void FastRow(const std::uint8_t* img, int w, int y, int t, int x0, int x1, std::uint16_t* out) {
  const std::uint8_t* p = img + static_cast<std::size_t>(y) * w;
  const int w1 = w, w2 = 2 * w, w3 = 3 * w;
  for (int x = x0; x < x1; ++x) {
    const int c = p[x];
    unsigned b = 0, d = 0;
    int sb = 0, sd = 0;
#define NRSLAM_FAST_K(k, off)                                      \
  {                                                                \
    const int v = p[x + (off)];                                    \
    const int db = v - c - t, dd = c - v - t;                      \
    b |= static_cast<unsigned>(db > 0) << (k);                     \
    d |= static_cast<unsigned>(dd > 0) << (k);                     \
    sb += db > 0 ? db : 0;                                         \
    sd += dd > 0 ? dd : 0;                                         \
  }
    NRSLAM_FAST_K(0, -w3)
    NRSLAM_FAST_K(1, -w3 + 1)
    NRSLAM_FAST_K(2, -w2 + 2)
    NRSLAM_FAST_K(3, -w1 + 3)
    NRSLAM_FAST_K(4, 3)
    NRSLAM_FAST_K(5, w1 + 3)
    NRSLAM_FAST_K(6, w2 + 2)
    NRSLAM_FAST_K(7, w3 + 1)
    NRSLAM_FAST_K(8, w3)
    NRSLAM_FAST_K(9, w3 - 1)
    NRSLAM_FAST_K(10, w2 - 2)
    NRSLAM_FAST_K(11, w1 - 3)
    NRSLAM_FAST_K(12, -3)
    NRSLAM_FAST_K(13, -w1 - 3)
    NRSLAM_FAST_K(14, -w2 - 2)
    NRSLAM_FAST_K(15, -w3 - 1)
#undef NRSLAM_FAST_K
    const unsigned cb = b | (b << 16), cd = d | (d << 16);
    unsigned ab = cb, ad = cd;
    ab &= cb >> 1; ad &= cd >> 1;
    ab &= cb >> 2; ad &= cd >> 2;
    ab &= cb >> 3; ad &= cd >> 3;
    ab &= cb >> 4; ad &= cd >> 4;
    ab &= cb >> 5; ad &= cd >> 5;
    ab &= cb >> 6; ad &= cd >> 6;
    ab &= cb >> 7; ad &= cd >> 7;
    ab &= cb >> 8; ad &= cd >> 8;
    const bool isb = (ab & 0xFFFFu) != 0, isd = (ad & 0xFFFFu) != 0;
    const int s = isb && isd ? (sb > sd ? sb : sd) : (isb ? sb : (isd ? sd : -1));
    out[x] = static_cast<std::uint16_t>(s + 1);
  }
}

}  // namespace

Status Detect(const Context& ctx, const DetectArgs& args, std::unique_ptr<Workspace>* ws_ptr, DetectResult* out) {
  if (!*ws_ptr) *ws_ptr = std::make_unique<CpuWorkspace>();
  auto& ws = static_cast<CpuWorkspace&>(**ws_ptr);
  const Pyramid& P = *args.pyramid;
  out->keypoints.clear();
  out->descriptors.clear();
  out->device.reset();
  if (P.num_levels == 0) return Status::Ok();
  const std::size_t total = static_cast<std::size_t>(P.total_pixels);
  ws.pyr.resize(total);
  ws.smooth.resize(total);
  ws.score.resize(total);
  ws.hsum.resize(total);
  const ko::Level& l0 = P.level[0];
  std::copy(args.gray, args.gray + static_cast<std::size_t>(l0.width) * l0.height, ws.pyr.begin());
  const int t = args.fast_threshold;
  ctx.impl().Run([&] {
    // Pyramid (sequential over levels, parallel over rows).
    for (int l = 1; l < P.num_levels; ++l) {
      const ko::Level& s = P.level[l - 1];
      const ko::Level& d = P.level[l];
      const std::uint8_t* src = ws.pyr.data() + s.offset;
      std::uint8_t* dst = ws.pyr.data() + d.offset;
      tbb::parallel_for(0, d.height, [&](int y) {
        for (int x = 0; x < d.width; ++x)
          dst[y * d.width + x] = ko::PyramidPixel(src, s.width, s.height, d.inv_x16, d.inv_y16, x, y);
      });
    }
    // Smoothing and FAST scores.
    for (int l = 0; l < P.num_levels; ++l) {
      const ko::Level& L = P.level[l];
      const std::uint8_t* img = ws.pyr.data() + L.offset;
      int* hs = ws.hsum.data() + L.offset;
      std::uint8_t* sm = ws.smooth.data() + L.offset;
      std::uint16_t* sc = ws.score.data() + L.offset;
      const int w = L.width, h = L.height;
      // Same integer sums as SmoothRow / the CUDA tile code; the interior without clamping so that
      // the loops vectorise.
      tbb::parallel_for(0, h, [&](int y) {
        const std::uint8_t* p = img + static_cast<std::size_t>(y) * w;
        int* o = hs + static_cast<std::size_t>(y) * w;
        const int r = ko::kSmoothRadius;
        for (int x = 0; x < std::min(r, w); ++x) o[x] = ko::SmoothRow(img, w, x, y);
        for (int x = r; x < w - r; ++x)
          o[x] = (p[x - 4] + p[x + 4]) + 8 * (p[x - 3] + p[x + 3]) + 28 * (p[x - 2] + p[x + 2]) +
                 56 * (p[x - 1] + p[x + 1]) + 70 * p[x];
        for (int x = std::max(r, w - r); x < w; ++x) o[x] = ko::SmoothRow(img, w, x, y);
      });
      tbb::parallel_for(0, h, [&](int y) {
        const int* rows[2 * ko::kSmoothRadius + 1];
        for (int k = -ko::kSmoothRadius; k <= ko::kSmoothRadius; ++k)
          rows[k + ko::kSmoothRadius] = hs + static_cast<std::size_t>(ko::ClampInt(y + k, 0, h - 1)) * w;
        std::uint8_t* so = sm + static_cast<std::size_t>(y) * w;
        for (int x = 0; x < w; ++x) {
          const int s = (rows[0][x] + rows[8][x]) + 8 * (rows[1][x] + rows[7][x]) + 28 * (rows[2][x] + rows[6][x]) +
                        56 * (rows[3][x] + rows[5][x]) + 70 * rows[4][x];
          so[x] = ko::SmoothFinish(s);
        }
        std::uint16_t* sco = sc + static_cast<std::size_t>(y) * w;
        std::fill(sco, sco + w, std::uint16_t{0});
        if (y < ko::kEdge || y >= h - ko::kEdge) return;
        FastRow(img, w, y, t, ko::kEdge, w - ko::kEdge, sco);
      });
    }
    // Candidates: NMS survivors with a positive Harris response, per row in row order.
    std::size_t rows = 0;
    for (int l = 0; l < P.num_levels; ++l) rows += P.level[l].height;
    ws.row_keys.resize(rows);
    std::size_t row0 = 0;
    for (int l = 0; l < P.num_levels; ++l) {
      const ko::Level& L = P.level[l];
      const std::uint8_t* img = ws.pyr.data() + L.offset;
      const std::uint16_t* sc = ws.score.data() + L.offset;
      tbb::parallel_for(0, L.height, [&](int y) {
        auto& v = ws.row_keys[row0 + y];
        v.clear();
        if (y < ko::kEdge || y >= L.height - ko::kEdge) return;
        for (int x = ko::kEdge; x < L.width - ko::kEdge; ++x) {
          if (!ko::NmsKeep(sc, L.width, x, y)) continue;
          const long long r = ko::HarrisResponse(img, L.width, x, y);
          if (r <= 0) continue;
          v.push_back(ko::CandidateKey(L.segment0 + ko::CellOf(L, x, y), r, y * L.width + x));
        }
      });
      row0 += L.height;
    }
  });
  ws.keys.clear();
  for (const auto& v : ws.row_keys) ws.keys.insert(ws.keys.end(), v.begin(), v.end());
  ctx.impl().Run([&] { tbb::parallel_sort(ws.keys.begin(), ws.keys.end()); });
  // Selection: the first per_cell keys of each segment, then the first max_features overall.
  std::vector<std::uint64_t> selected;
  selected.reserve(std::min<std::size_t>(ws.keys.size(), static_cast<std::size_t>(args.max_features)));
  std::size_t start = 0;
  for (std::size_t i = 0; i < ws.keys.size() && static_cast<int>(selected.size()) < args.max_features; ++i) {
    const int seg = ko::KeySegment(ws.keys[i]);
    if (i == 0 || ko::KeySegment(ws.keys[i - 1]) != seg) start = i;
    const int l = ko::LevelOfSegment(P, seg);
    if (static_cast<int>(i - start) < P.level[l].per_cell) selected.push_back(ws.keys[i]);
  }
  const int n = static_cast<int>(selected.size());
  out->keypoints.resize(n);
  out->descriptors.resize(n);
  ctx.impl().Run([&] {
    tbb::parallel_for(0, n, [&](int i) {
      const std::uint64_t key = selected[i];
      const int l = ko::LevelOfSegment(P, ko::KeySegment(key));
      const ko::Level& L = P.level[l];
      const int pix = ko::KeyPixel(key);
      const int x = pix % L.width, y = pix / L.width;
      const std::uint8_t* img = ws.pyr.data() + L.offset;
      long long m10 = 0, m01 = 0;
      for (int dy = -ko::kPatchRadius; dy <= ko::kPatchRadius; ++dy) ko::MomentRow(img, L.width, x, y, dy, &m10, &m01);
      ko::Keypoint kp;
      const int bin = ko::AngleBin(m10, m01, &kp.angle_deg);
      kp.x = (static_cast<float>(x) + 0.5f) * L.scale_x - 0.5f;
      kp.y = (static_cast<float>(y) + 0.5f) * L.scale_y - 0.5f;
      kp.response = static_cast<float>(ko::HarrisResponse(img, L.width, x, y));
      kp.level = l;
      kp.level_x = x;
      kp.level_y = y;
      out->keypoints[i] = kp;
      const std::uint8_t* sm = ws.smooth.data() + L.offset;
      const ko::Test* tests = args.tests + static_cast<std::size_t>(bin) * ko::kBits;
      Descriptor d{};
      for (int k = 0; k < ko::kBits; ++k) d[k >> 5] |= ko::TestBit(sm, L.width, x, y, tests[k]) << (k & 31);
      out->descriptors[i] = d;
    });
  });
  return Status::Ok();
}

namespace {

// Best / second-best over all trains for queries [i0, i1). The body is compiled twice: with the
// popcnt instruction (chosen at run time when the CPU has it) and portable.
#define NRSLAM_ORB_BEST_BODY                                                                  \
  for (int i = i0; i < i1; ++i) {                                                             \
    std::uint64_t a[4];                                                                       \
    std::memcpy(a, q[i].data(), sizeof(a));                                                   \
    int best = kNoSecond, second = kNoSecond, idx = -1;                                       \
    for (int j = 0; j < nt; ++j) {                                                            \
      std::uint64_t b[4];                                                                     \
      std::memcpy(b, t[j].data(), sizeof(b));                                                 \
      const int d = static_cast<int>(__builtin_popcountll(a[0] ^ b[0]) + __builtin_popcountll(a[1] ^ b[1]) + \
                                     __builtin_popcountll(a[2] ^ b[2]) + __builtin_popcountll(a[3] ^ b[3])); \
      if (d < best) {                                                                         \
        second = best;                                                                        \
        best = d;                                                                             \
        idx = j;                                                                              \
      } else if (d < second) {                                                                \
        second = d;                                                                           \
      }                                                                                       \
    }                                                                                         \
    out[i] = BestMatch{idx, best, second};                                                    \
  }

#if defined(__x86_64__) && defined(__GNUC__)
__attribute__((target("popcnt"))) void BestRangePopcnt(const Descriptor* q, int i0, int i1, const Descriptor* t,
                                                       int nt, BestMatch* out) {
  NRSLAM_ORB_BEST_BODY
}
bool HavePopcnt() {
  static const bool has = __builtin_cpu_supports("popcnt");
  return has;
}
#endif
void BestRangeGeneric(const Descriptor* q, int i0, int i1, const Descriptor* t, int nt, BestMatch* out) {
  NRSLAM_ORB_BEST_BODY
}
#undef NRSLAM_ORB_BEST_BODY

void BestOver(const Descriptor* q, int nq, const Descriptor* t, int nt, BestMatch* out) {
  tbb::parallel_for(tbb::blocked_range<int>(0, nq, 32), [&](const tbb::blocked_range<int>& r) {
#if defined(__x86_64__) && defined(__GNUC__)
    if (HavePopcnt()) {
      BestRangePopcnt(q, r.begin(), r.end(), t, nt, out);
      return;
    }
#endif
    BestRangeGeneric(q, r.begin(), r.end(), t, nt, out);
  });
}
}  // namespace

Status Match(const Context& ctx, const Descriptor* a, int na, const Descriptor* b, int nb, BestMatch* ab,
             BestMatch* ba) {
  ctx.impl().Run([&] {
    BestOver(a, na, b, nb, ab);
    if (ba != nullptr) BestOver(b, nb, a, na, ba);
  });
  return Status::Ok();
}

}  // namespace nrslam::backends::orb::cpu
