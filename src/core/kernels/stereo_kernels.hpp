// Internal: per-pixel element functions of the stereo matcher, shared by the CPU loops and the
// CUDA kernels (NRSLAM_HD). Integer arithmetic wherever it decides a result, so both backends
// agree bit for bit up to the floating-point sub-pixel step.
//
// Image layout: grey images are padded by kPadX columns and kPadY rows on each side (border
// replicated) so that every census window is inside the buffer; `pitch` is the padded width.
// Cost/aggregation volumes are [y][x][k] with k = d - min_disparity and a per-pixel stride
// `dstride` (num_disp rounded up to a multiple of 8).
#pragma once

#include <cstdint>

#include "kernels/hd.hpp"

namespace nrslam::kernels {

constexpr int kCensusW = 9;
constexpr int kCensusH = 7;
constexpr int kPadX = kCensusW / 2;  // 4
constexpr int kPadY = kCensusH / 2;  // 3
constexpr int kMaxCensusCost = kCensusW * kCensusH - 1;  // 62 bits used (centre excluded)
constexpr std::uint16_t kPathBig = 0x3FFF;  // "no value" inside path recurrences

// Per-pixel flags of the left image.
constexpr std::uint8_t kFlagSaturated = 1;
constexpr std::uint8_t kFlagTexturePoor = 2;
constexpr std::uint8_t kFlagLeftMask = kFlagSaturated | kFlagTexturePoor;
// Set on pixel (x, y) when the right image is saturated there.
constexpr std::uint8_t kFlagRightSaturated = 4;

struct StereoParams {
  int width = 0;
  int height = 0;
  int pitch = 0;        // padded image width (width + 2 kPadX)
  int min_disp = 0;
  int num_disp = 0;
  int dstride = 0;      // num_disp rounded up to a multiple of 8
  int p1 = 10;
  int p2 = 120;
  int p2_gamma = 0;
  int uniqueness = 5;   // percent
  int subpixel = 2;     // 0 none, 1 parabola, 2 equiangular
  int lr_check = 1;
  int lr_max_diff = 1;
  int saturation = 250;
  int texture_min_sum = 0;  // minimum sum of |I(x+1)-I(x)| over the census window
};

NRSLAM_HD int RoundUp8(int v) { return (v + 7) & ~7; }

// Portable 64-bit population count (same body on both compilers).
NRSLAM_HD int PopCount64(std::uint64_t v) {
  v = v - ((v >> 1) & 0x5555555555555555ull);
  v = (v & 0x3333333333333333ull) + ((v >> 2) & 0x3333333333333333ull);
  v = (v + (v >> 4)) & 0x0F0F0F0F0F0F0F0Full;
  return static_cast<int>((v * 0x0101010101010101ull) >> 56);
}

// Census string of the pixel whose padded-image pointer is `c` (the window centre).
NRSLAM_HD std::uint64_t CensusAt(const std::uint8_t* c, int pitch) {
  const int centre = c[0];
  std::uint64_t bits = 0;
  for (int dy = -kPadY; dy <= kPadY; ++dy) {
    const std::uint8_t* row = c + dy * pitch;
    for (int dx = -kPadX; dx <= kPadX; ++dx) {
      if (dx == 0 && dy == 0) continue;
      bits = (bits << 1) | (row[dx] < centre ? 1u : 0u);
    }
  }
  return bits;
}

// True when the pixel at `c` or one of its 8 neighbours is >= saturation (highlight plus a
// one-pixel margin, where the census windows are corrupted most).
NRSLAM_HD bool SaturatedAt(const std::uint8_t* c, int pitch, int saturation) {
  for (int dy = -1; dy <= 1; ++dy)
    for (int dx = -1; dx <= 1; ++dx)
      if (c[dy * pitch + dx] >= saturation) return true;
  return false;
}

// Flags of pixel (x, y): left saturation, the left texture gate (sum of |horizontal
// differences| inside the census window) and right saturation; `l`/`r` point at the pixel in
// the padded left/right images.
NRSLAM_HD std::uint8_t PixelFlags(const std::uint8_t* c, const std::uint8_t* r, int pitch, int saturation,
                                  int texture_min_sum) {
  std::uint8_t f = 0;
  if (SaturatedAt(c, pitch, saturation)) f |= kFlagSaturated;
  if (SaturatedAt(r, pitch, saturation)) f |= kFlagRightSaturated;
  if (texture_min_sum > 0) {
    int sum = 0;
    for (int dy = -kPadY; dy <= kPadY; ++dy) {
      const std::uint8_t* row = c + dy * pitch;
      for (int dx = -kPadX; dx < kPadX; ++dx) {
        const int a = row[dx], b = row[dx + 1];
        sum += a > b ? a - b : b - a;
      }
    }
    if (sum < texture_min_sum) f |= kFlagTexturePoor;
  }
  return f;
}

// Matching cost of left pixel x against disparity min_disp + k (right pixel x - d).
NRSLAM_HD int MatchCost(const std::uint64_t* census_left_row, const std::uint64_t* census_right_row, int x, int d,
                        int width) {
  const int xr = x - d;
  if (xr < 0 || xr >= width) return kMaxCensusCost;
  return PopCount64(census_left_row[x] ^ census_right_row[xr]);
}

// P2 across an intensity step of |ia - ib| grey levels.
NRSLAM_HD int EdgeP2(int p1, int p2, int gamma, int ia, int ib) {
  if (gamma <= 0) return p2;
  const int diff = ia > ib ? ia - ib : ib - ia;
  const int v = (p2 * gamma) / (gamma + diff);
  return v > p1 ? v : p1;
}

// Number of path start pixels of direction (dx, dy) and the i-th of them: the pixels whose
// predecessor p - (dx, dy) is outside the image.
NRSLAM_HD int PathStartCount(int dx, int dy, int w, int h) {
  return (dy != 0 ? w : 0) + (dx != 0 ? (dy != 0 ? h - 1 : h) : 0);
}
NRSLAM_HD void PathStart(int i, int dx, int dy, int w, int h, int* x, int* y) {
  const int row_starts = dy != 0 ? w : 0;
  if (i < row_starts) {
    *x = i;
    *y = dy > 0 ? 0 : h - 1;
    return;
  }
  const int j = i - row_starts;
  *x = dx > 0 ? 0 : w - 1;
  *y = dy == 0 ? j : (dy > 0 ? j + 1 : h - 2 - j);
}
// The eight directions; the first four are used by 4-path aggregation.
NRSLAM_HD void PathDirection(int i, int* dx, int* dy) {
  const int dxs[8] = {1, -1, 0, 0, 1, -1, 1, -1};
  const int dys[8] = {0, 0, 1, -1, 1, -1, -1, 1};
  *dx = dxs[i];
  *dy = dys[i];
}

// Sub-pixel offset in [-0.5, 0.5] from the costs at best-1, best, best+1.
NRSLAM_HD float SubpixelOffset(int cm, int c0, int cp, int method) {
  if (method == 1) {
    const int den = cm - 2 * c0 + cp;
    if (den <= 0) return 0.0f;
    float o = static_cast<float>(cm - cp) / static_cast<float>(2 * den);
    return o < -0.5f ? -0.5f : (o > 0.5f ? 0.5f : o);
  }
  if (method == 2) {
    const int den = cm > cp ? cm - c0 : cp - c0;
    if (den <= 0) return 0.0f;
    float o = 0.5f * static_cast<float>(cm - cp) / static_cast<float>(den);
    return o < -0.5f ? -0.5f : (o > 0.5f ? 0.5f : o);
  }
  return 0.0f;
}

struct WtaResult {
  float disparity;   // min_disp + best + sub-pixel offset
  float confidence;  // (c2 - c1) / c2, 0..1
  int best;          // index k of the minimum
  bool unique;
};

// The decision from the best index, its cost c1, the best cost c2 more than one index away
// (0x7FFFFFFF when there is none) and the costs cm, cp at best - 1 and best + 1 (read only when
// both exist).
NRSLAM_HD WtaResult WtaFromValues(int best, int c1, int c2, int cm, int cp, const StereoParams& p) {
  WtaResult r;
  r.best = best;
  r.unique = c2 == 0x7FFFFFFF || static_cast<long long>(c2) * (100 - p.uniqueness) >= static_cast<long long>(c1) * 100;
  if (c2 == 0x7FFFFFFF)
    r.confidence = 1.0f;
  else
    r.confidence = c2 > 0 ? static_cast<float>(c2 - c1) / static_cast<float>(c2) : 0.0f;
  float off = 0.0f;
  if (best > 0 && best + 1 < p.num_disp) off = SubpixelOffset(cm, c1, cp, p.subpixel);
  r.disparity = static_cast<float>(p.min_disp + best) + off;
  return r;
}

// The same with the costs read from the aggregated costs s of the pixel.
NRSLAM_HD WtaResult WtaFromBest(const std::uint16_t* s, int best, int c1, int c2, const StereoParams& p) {
  const bool inner = best > 0 && best + 1 < p.num_disp;
  return WtaFromValues(best, c1, c2, inner ? s[best - 1] : 0, inner ? s[best + 1] : 0, p);
}

// Winner-take-all over the aggregated costs s[0..num_disp) of one left pixel: the first index
// of the minimum wins.
NRSLAM_HD WtaResult WtaLeft(const std::uint16_t* s, const StereoParams& p) {
  int best = 0;
  int c1 = s[0];
  for (int k = 1; k < p.num_disp; ++k) {
    const int c = s[k];
    if (c < c1) {
      c1 = c;
      best = k;
    }
  }
  int c2 = 0x7FFFFFFF;
  for (int k = 0; k < p.num_disp; ++k) {
    const int dk = k - best;
    if (dk >= -1 && dk <= 1) continue;
    const int c = s[k];
    if (c < c2) c2 = c;
  }
  return WtaFromBest(s, best, c1, c2, p);
}

// Integer disparity index of right pixel xr from the same volume: min over k of S(y, xr + d, k).
// `srow` is the aggregated row y ([x][k], stride dstride). Returns -1 if no left pixel matches.
NRSLAM_HD int WtaRight(const std::uint16_t* srow, int xr, const StereoParams& p) {
  int best = -1;
  int c1 = 0x7FFFFFFF;
  for (int k = 0; k < p.num_disp; ++k) {
    const int xl = xr + p.min_disp + k;
    if (xl < 0 || xl >= p.width) continue;
    const int c = srow[static_cast<long long>(xl) * p.dstride + k];
    if (c < c1) {
      c1 = c;
      best = k;
    }
  }
  return best;
}

// Final decision for one left pixel: true = valid (unique, not flagged, its match not
// saturated, left-right consistent). `flags_row` are the flags of the row; `right_at(xr)` gives
// the right-view disparity index of pixel xr of the row (-1 = none).
template <typename RightAt>
NRSLAM_HD bool FinalizePixelWith(const WtaResult& w, int x, const std::uint8_t* flags_row, const RightAt& right_at,
                                 const StereoParams& p) {
  bool ok = w.unique && (flags_row[x] & kFlagLeftMask) == 0;
  const float xrf = static_cast<float>(x) - w.disparity;
  const int xr = static_cast<int>(xrf + 0.5f + 2048.0f) - 2048;  // round half up, also for negatives
  if (ok && xr >= 0 && xr < p.width && (flags_row[xr] & kFlagRightSaturated) != 0) ok = false;
  if (ok && p.lr_check) {
    if (xr < 0 || xr >= p.width) {
      ok = false;
    } else {
      const int kr = right_at(xr);
      if (kr < 0) {
        ok = false;
      } else {
        const float dr = static_cast<float>(p.min_disp + kr);
        const float diff = w.disparity - dr;
        ok = (diff < 0 ? -diff : diff) <= static_cast<float>(p.lr_max_diff);
      }
    }
  }
  return ok;
}

struct RightRowArray {
  const std::int16_t* row;
  NRSLAM_HD int operator()(int xr) const { return row[xr]; }
};

// The same with the right-view disparity indices of the row in an array (-1 = none).
NRSLAM_HD bool FinalizePixel(const WtaResult& w, int x, const std::uint8_t* flags_row, const std::int16_t* right_row,
                             const StereoParams& p) {
  return FinalizePixelWith(w, x, flags_row, RightRowArray{right_row}, p);
}

// Speckle relation of two 4-neighbours (both valid): disparities within `range` px. Symmetric,
// so the speckle regions are the connected components of this relation on either backend.
NRSLAM_HD bool SpeckleLinked(float da, float db, float range) {
  const float d = da - db;
  return (d < 0 ? -d : d) <= range;
}

}  // namespace nrslam::kernels
