// Internal: element functions of the native ORB-class front end (FAST-9 corners, Harris ranking,
// intensity-centroid orientation, rotated BRIEF), shared by the CPU and CUDA backends. Everything
// that decides which keypoints exist and which descriptor bits are set is integer arithmetic, so
// both backends compute the same values; only the reported sub-quantities (angle in degrees,
// level-0 coordinates) are floating point.
//
// Image layout: every pyramid level is a dense width x height 8-bit array (pitch = width); the
// levels lie one after another in one allocation (Level::offset).
#pragma once

#include <cmath>
#include <cstdint>

#include "kernels/hd.hpp"

namespace nrslam::kernels::orb {

constexpr int kMaxLevels = 8;
constexpr int kPatchRadius = 15;   // orientation disc radius (patch 31 x 31)
constexpr int kTestRadius = 13;    // BRIEF test points lie in this disc (before rounding of the rotation)
constexpr int kEdge = 16;          // keypoints keep this distance from every level border
constexpr int kSmoothRadius = 4;   // 9-tap binomial [1 8 28 56 70 56 28 8 1] / 256 per axis
constexpr int kBits = 256;
constexpr int kWords = kBits / 32;
constexpr int kAngleBins = 64;     // descriptor rotation is quantised to 360/64 = 5.625 degrees
constexpr int kSegmentShift = 49;  // sort key: [63..49] segment (level, cell), [48..25] score, [24..0] pixel
constexpr int kScoreShift = 25;

struct Level {
  int width = 0, height = 0;
  long long offset = 0;     // of the level in the pyramid / smoothed / score arrays
  int inv_x16 = 65536;      // source step per destination pixel from the previous level, 16.16
  int inv_y16 = 65536;
  float scale_x = 1, scale_y = 1;  // level-0 pixels per level pixel
  int cells_x = 1, cells_y = 1;
  int per_cell = 0;         // keypoints kept per cell of this level
  int segment0 = 0;         // first segment id of this level (segment = segment0 + cell)
};

struct Pyramid {
  int num_levels = 0;
  Level level[kMaxLevels];
  long long total_pixels = 0;
};

// One test: compare the smoothed intensity at (x1, y1) with (x2, y2), offsets from the keypoint.
struct Test {
  std::int8_t x1, y1, x2, y2;
};

// Output keypoint (level-0 pixels).
struct Keypoint {
  float x, y;
  float angle_deg;   // [0, 360), image axes (x right, y down), from the intensity centroid
  float response;    // Harris response (scaled integer, see HarrisResponse)
  int level;
  int level_x, level_y;
};

// ---- pyramid ----------------------------------------------------------------------------------
// Bilinear sample of the previous level at destination pixel (x, y), 8-bit fixed point weights.
NRSLAM_HD std::uint8_t PyramidPixel(const std::uint8_t* src, int sw, int sh, int inv_x16, int inv_y16, int x, int y) {
  int sx = static_cast<int>((static_cast<long long>(2 * x + 1) * inv_x16) >> 1) - 32768;
  int sy = static_cast<int>((static_cast<long long>(2 * y + 1) * inv_y16) >> 1) - 32768;
  if (sx < 0) sx = 0;
  if (sy < 0) sy = 0;
  int x0 = sx >> 16, y0 = sy >> 16;
  int fx = (sx >> 8) & 255, fy = (sy >> 8) & 255;
  if (x0 >= sw - 1) { x0 = sw - 1; fx = 0; }
  if (y0 >= sh - 1) { y0 = sh - 1; fy = 0; }
  const int x1 = x0 + (fx > 0 ? 1 : 0), y1 = y0 + (fy > 0 ? 1 : 0);
  const int p00 = src[y0 * sw + x0], p01 = src[y0 * sw + x1];
  const int p10 = src[y1 * sw + x0], p11 = src[y1 * sw + x1];
  const int v = (256 - fx) * (256 - fy) * p00 + fx * (256 - fy) * p01 + (256 - fx) * fy * p10 + fx * fy * p11;
  return static_cast<std::uint8_t>((v + 32768) >> 16);
}

// ---- smoothing (descriptor input) -------------------------------------------------------------
NRSLAM_HD int BinomialWeight(int k) {  // k in [-4, 4]
  const int a = k < 0 ? -k : k;
  return a == 0 ? 70 : a == 1 ? 56 : a == 2 ? 28 : a == 3 ? 8 : 1;
}
NRSLAM_HD int ClampInt(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }
// Horizontal pass at (x, y) (borders replicated): sum of weights * pixels, <= 255 * 256.
NRSLAM_HD int SmoothRow(const std::uint8_t* img, int w, int x, int y) {
  int s = 0;
  for (int k = -kSmoothRadius; k <= kSmoothRadius; ++k) s += BinomialWeight(k) * img[y * w + ClampInt(x + k, 0, w - 1)];
  return s;
}
// Vertical pass over horizontal sums; `rows(k)` gives the horizontal sum of row y + k.
NRSLAM_HD std::uint8_t SmoothFinish(int sum) { return static_cast<std::uint8_t>((sum + 32768) >> 16); }

// ---- FAST-9 -----------------------------------------------------------------------------------
NRSLAM_HD int CircleDx(int k) {
  // Bresenham circle of radius 3, clockwise from the top.
  constexpr int dx[16] = {0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1};
  return dx[k];
}
NRSLAM_HD int CircleDy(int k) {
  constexpr int dy[16] = {-3, -3, -2, -1, 0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3};
  return dy[k];
}
// True when the 16-bit circular mask has 9 consecutive set bits.
NRSLAM_HD bool HasArc9(unsigned m) {
  const unsigned c = m | (m << 16);
  unsigned a = c;
  for (int i = 1; i < 9; ++i) a &= c >> i;
  return (a & 0xFFFFu) != 0;
}
// FAST-9 score at (x, y) of a w-wide image: 0 when not a corner, otherwise 1 + the larger of the
// sums of (|p - c| - t) over the brighter and over the darker circle pixels (Rosten & Drummond's
// sum-of-differences score). The caller keeps (x, y) >= 3 pixels from the borders.
NRSLAM_HD int FastScore(const std::uint8_t* img, int w, int x, int y, int t) {
  const int c = img[y * w + x];
  // Exact pre-test: a 9-pixel arc covers two neighbouring compass points (0/4/8/12).
  {
    const int p0 = img[(y - 3) * w + x], p4 = img[y * w + x + 3], p8 = img[(y + 3) * w + x], p12 = img[y * w + x - 3];
    const unsigned b = (p0 > c + t ? 1u : 0u) | (p4 > c + t ? 2u : 0u) | (p8 > c + t ? 4u : 0u) | (p12 > c + t ? 8u : 0u);
    const unsigned d = (p0 < c - t ? 1u : 0u) | (p4 < c - t ? 2u : 0u) | (p8 < c - t ? 4u : 0u) | (p12 < c - t ? 8u : 0u);
    const unsigned rb = b & ((b >> 1) | (b << 3)) & 15u, rd = d & ((d >> 1) | (d << 3)) & 15u;
    if (rb == 0 && rd == 0) return 0;
  }
  unsigned bright = 0, dark = 0;
  int sb = 0, sd = 0;
  for (int k = 0; k < 16; ++k) {  // branch-free: v - c - t > 0 exactly when v is brighter
    const int v = img[(y + CircleDy(k)) * w + x + CircleDx(k)];
    const int db = v - c - t, dd = c - v - t;
    bright |= (db > 0 ? 1u : 0u) << k;
    dark |= (dd > 0 ? 1u : 0u) << k;
    sb += db > 0 ? db : 0;
    sd += dd > 0 ? dd : 0;
  }
  const bool b = HasArc9(bright), d = HasArc9(dark);
  if (!b && !d) return 0;
  const int s = b && d ? (sb > sd ? sb : sd) : (b ? sb : sd);
  return 1 + s;
}

// 3x3 non-maximum suppression on a score map; ties go to the lower pixel index. The caller keeps
// (x, y) >= 1 pixel from the borders.
NRSLAM_HD bool NmsKeep(const std::uint16_t* score, int w, int x, int y) {
  const int s = score[y * w + x];
  if (s == 0) return false;
  for (int dy = -1; dy <= 1; ++dy)
    for (int dx = -1; dx <= 1; ++dx) {
      if (dx == 0 && dy == 0) continue;
      const int q = score[(y + dy) * w + x + dx];
      if (q > s || (q == s && (dy < 0 || (dy == 0 && dx < 0)))) return false;
    }
  return true;
}

// Harris response over a 7 x 7 block of 3 x 3 Sobel gradients, exact integer:
// 25 (a b - c^2) - (a + b)^2 = 25 (det - 0.04 trace^2).
NRSLAM_HD long long HarrisResponse(const std::uint8_t* img, int w, int x, int y) {
  long long a = 0, b = 0, c = 0;
  for (int dy = -3; dy <= 3; ++dy)
    for (int dx = -3; dx <= 3; ++dx) {
      const std::uint8_t* p = img + (y + dy) * w + (x + dx);
      const int gx = (p[-w + 1] + 2 * p[1] + p[w + 1]) - (p[-w - 1] + 2 * p[-1] + p[w - 1]);
      const int gy = (p[w - 1] + 2 * p[w] + p[w + 1]) - (p[-w - 1] + 2 * p[-w] + p[-w + 1]);
      a += gx * gx;
      b += gy * gy;
      c += gx * gy;
    }
  return 25 * (a * b - c * c) - (a + b) * (a + b);
}

// ---- candidate sort keys ----------------------------------------------------------------------
// Ascending order of the key = by segment (level, cell), then descending score, then pixel index.
NRSLAM_HD std::uint32_t ScoreBits24(long long response) {
  const float f = static_cast<float>(response);  // > 0
  std::uint32_t bits;
  // Bit copy without memcpy (device-safe): positive floats order like their bit patterns.
  union {
    float f;
    std::uint32_t u;
  } cvt;
  cvt.f = f;
  bits = cvt.u >> 7;  // 24 bits: exponent and 16 mantissa bits
  return 0xFFFFFFu - bits;
}
NRSLAM_HD std::uint64_t CandidateKey(int segment, long long response, int pixel) {
  return (static_cast<std::uint64_t>(segment) << kSegmentShift) |
         (static_cast<std::uint64_t>(ScoreBits24(response)) << kScoreShift) | static_cast<std::uint64_t>(pixel);
}
NRSLAM_HD int KeySegment(std::uint64_t key) { return static_cast<int>(key >> kSegmentShift); }
NRSLAM_HD int KeyPixel(std::uint64_t key) { return static_cast<int>(key & ((1ull << kScoreShift) - 1)); }
NRSLAM_HD int LevelOfSegment(const Pyramid& p, int segment) {
  int l = 0;
  while (l + 1 < p.num_levels && p.level[l + 1].segment0 <= segment) ++l;
  return l;
}
NRSLAM_HD int CellOf(const Level& lv, int x, int y) {
  return (y * lv.cells_y / lv.height) * lv.cells_x + x * lv.cells_x / lv.width;
}

// ---- orientation ------------------------------------------------------------------------------
// Half-width of the orientation disc at row offset dy: the largest u with u^2 + dy^2 <= r^2.
NRSLAM_HD int DiscHalfWidth(int dy) {
  int u = 0;
  while ((u + 1) * (u + 1) + dy * dy <= kPatchRadius * kPatchRadius) ++u;
  return u;
}
// First moments of one disc row at offset dy (unsmoothed level image).
NRSLAM_HD void MomentRow(const std::uint8_t* img, int w, int x, int y, int dy, long long* m10, long long* m01) {
  const int u = DiscHalfWidth(dy);
  const std::uint8_t* row = img + (y + dy) * w + x;
  long long s10 = 0, s = 0;
  for (int dx = -u; dx <= u; ++dx) {
    s10 += dx * row[dx];
    s += row[dx];
  }
  *m10 += s10;
  *m01 += dy * s;
}
// Angle bin (0 .. kAngleBins-1) and angle in degrees from the moments.
NRSLAM_HD int AngleBin(long long m10, long long m01, float* angle_deg) {
  const double kTwoPi = 6.283185307179586;
  double a = atan2(static_cast<double>(m01), static_cast<double>(m10));
  if (a < 0) a += kTwoPi;
  *angle_deg = static_cast<float>(a * (360.0 / kTwoPi));
  int b = static_cast<int>(floor(a * (kAngleBins / kTwoPi) + 0.5));
  return b >= kAngleBins ? b - kAngleBins : b;
}

// ---- descriptor -------------------------------------------------------------------------------
// Bit k of the descriptor: smoothed(p + t.x1y1) < smoothed(p + t.x2y2) with the rotated test t.
NRSLAM_HD unsigned TestBit(const std::uint8_t* smooth, int w, int x, int y, Test t) {
  const int c = y * w + x;
  return smooth[c + t.y1 * w + t.x1] < smooth[c + t.y2 * w + t.x2] ? 1u : 0u;
}

}  // namespace nrslam::kernels::orb
