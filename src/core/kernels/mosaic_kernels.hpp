// Element functions of the template map (planar TSDF + multi-band blending), shared by the CPU
// (TBB loops) and CUDA (kernels) backends. POD types only; no Eigen.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#include "kernels/hd.hpp"
#include "nrslam/core/types.hpp"

namespace nrslam::kernels {

inline constexpr int kMaxBlurRadius = 48;
inline constexpr std::uint64_t kEmptyKey = ~0ull;
inline constexpr std::int32_t kNoPoint = -1;

// Pixel classes of an integration.
enum : std::uint8_t {
  kPixNone = 0,      // nothing to do
  kPixMerge = 1,     // the z-buffer winner is merged
  kPixConflict = 2,  // the winner lies in front of the observed surface beyond the band
  kPixCovered = 3,   // a neighbour's winner covers the pixel
  kPixNew = 4,       // a new point
  kPixNoDepth = 5,   // a winner, but no depth here
};

struct Rigid {  // x -> R x + t, row-major R
  float r[9];
  float t[3];
};
struct Pinhole {
  int w = 0, h = 0;
  float fx = 0, fy = 0, cx = 0, cy = 0;
};

NRSLAM_HD Float3 Apply(const Rigid& T, const Float3& p) {
  return {T.r[0] * p.x + T.r[1] * p.y + T.r[2] * p.z + T.t[0], T.r[3] * p.x + T.r[4] * p.y + T.r[5] * p.z + T.t[1],
          T.r[6] * p.x + T.r[7] * p.y + T.r[8] * p.z + T.t[2]};
}
NRSLAM_HD Float3 Rotate(const Rigid& T, const Float3& p) {
  return {T.r[0] * p.x + T.r[1] * p.y + T.r[2] * p.z, T.r[3] * p.x + T.r[4] * p.y + T.r[5] * p.z,
          T.r[6] * p.x + T.r[7] * p.y + T.r[8] * p.z};
}
NRSLAM_HD Float3 Add(const Float3& a, const Float3& b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
NRSLAM_HD Float3 Sub(const Float3& a, const Float3& b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
NRSLAM_HD Float3 Scale(const Float3& a, float s) { return {a.x * s, a.y * s, a.z * s}; }
NRSLAM_HD float Dot(const Float3& a, const Float3& b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
NRSLAM_HD Float3 Cross(const Float3& a, const Float3& b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
NRSLAM_HD Float3 Lerp(const Float3& a, const Float3& b, float t) {
  return {a.x + t * (b.x - a.x), a.y + t * (b.y - a.y), a.z + t * (b.z - a.z)};
}
NRSLAM_HD Float3 Normalized(const Float3& a) {
  const float n = sqrtf(Dot(a, a));
  return n > 0 ? Scale(a, 1.f / n) : Float3{0, 0, 0};
}

// Brown & Lowe's confidence: w(u) w(v), w falling linearly from 1 at the centre to 0 at the border.
NRSLAM_HD float BorderConfidence(float u, float v, int w, int h, bool enabled) {
  if (!enabled) return 1.f;
  const float a = 1.f - fabsf(2.f * u / static_cast<float>(w - 1) - 1.f);
  const float b = 1.f - fabsf(2.f * v / static_cast<float>(h - 1) - 1.f);
  return (a > 0 ? a : 0.f) * (b > 0 ? b : 0.f);
}

NRSLAM_HD bool DepthValid(float d, float dmin, float dmax) { return d >= dmin && d <= dmax; }

// z-buffer key: the depth's bits (positive floats order like their bits) and the point index, so
// that the nearest point wins and ties go to the smaller index on both backends.
NRSLAM_HD std::uint64_t DepthKey(float z, std::int32_t idx) {
  std::uint32_t bits;
  memcpy(&bits, &z, 4);
  return (static_cast<std::uint64_t>(bits) << 32) | static_cast<std::uint32_t>(idx);
}
NRSLAM_HD std::int32_t KeyIndex(std::uint64_t key) {
  return key == kEmptyKey ? kNoPoint : static_cast<std::int32_t>(key & 0xffffffffu);
}

// Camera-frame point of a point in world coordinates; projection (u, v, z) or false.
NRSLAM_HD bool ProjectPoint(const Rigid& T_cw, const Pinhole& K, const Float3& xw, float zmin, Float3* uvz,
                            int* pixel) {
  const Float3 c = Apply(T_cw, xw);
  if (!(c.z > zmin)) return false;
  const float u = K.fx * c.x / c.z + K.cx, v = K.fy * c.y / c.z + K.cy;
  if (!(u >= -0.5f && v >= -0.5f && u < K.w - 0.5f && v < K.h - 0.5f)) return false;
  int iu = static_cast<int>(floorf(u + 0.5f)), iv = static_cast<int>(floorf(v + 0.5f));
  iu = iu < 0 ? 0 : (iu >= K.w ? K.w - 1 : iu);
  iv = iv < 0 ? 0 : (iv >= K.h ? K.h - 1 : iv);
  *uvz = {u, v, c.z};
  *pixel = iv * K.w + iu;
  return true;
}

// Depth at a sub-pixel position: bilinear when the four neighbours are valid and within `band` of
// each other, else the nearest pixel's.
NRSLAM_HD float SampleDepth(const float* depth, int w, int h, float u, float v, float dmin, float dmax, float band) {
  int u0 = static_cast<int>(floorf(u)), v0 = static_cast<int>(floorf(v));
  const int un = static_cast<int>(floorf(u + 0.5f)), vn = static_cast<int>(floorf(v + 0.5f));
  const int uc = un < 0 ? 0 : (un >= w ? w - 1 : un), vc = vn < 0 ? 0 : (vn >= h ? h - 1 : vn);
  const float dn = depth[vc * w + uc];
  if (u0 < 0 || v0 < 0 || u0 + 1 >= w || v0 + 1 >= h) return dn;
  const float d00 = depth[v0 * w + u0], d01 = depth[v0 * w + u0 + 1], d10 = depth[(v0 + 1) * w + u0],
              d11 = depth[(v0 + 1) * w + u0 + 1];
  if (!DepthValid(d00, dmin, dmax) || !DepthValid(d01, dmin, dmax) || !DepthValid(d10, dmin, dmax) ||
      !DepthValid(d11, dmin, dmax))
    return dn;
  // The four depths are valid (finite, >= dmin > 0), so plain comparisons give fminf / fmaxf's
  // values exactly (and are inlined on the CPU, where fminf / fmaxf are library calls).
  const float m0 = d00 < d01 ? d00 : d01, m1 = d10 < d11 ? d10 : d11;
  const float M0 = d00 > d01 ? d00 : d01, M1 = d10 > d11 ? d10 : d11;
  const float lo = m0 < m1 ? m0 : m1, hi = M0 > M1 ? M0 : M1;
  if (hi - lo > band) return dn;
  const float a = u - u0, b = v - v0;
  return (1 - b) * ((1 - a) * d00 + a * d01) + b * ((1 - a) * d10 + a * d11);
}

// The four pixels and weights of a bilinear sample at (u, v), clamped to the image; SampleAt
// applies them to an image. SampleBilinear(img, ...) = SampleAt(img, BilinearAt(...)).
struct BilinearTaps {
  int i00 = 0, i01 = 0, i10 = 0, i11 = 0;
  float a = 0, b = 0;
};
NRSLAM_HD BilinearTaps BilinearAt(int w, int h, float u, float v) {
  float uu = u < 0 ? 0.f : (u > w - 1 ? static_cast<float>(w - 1) : u);
  float vv = v < 0 ? 0.f : (v > h - 1 ? static_cast<float>(h - 1) : v);
  int u0 = static_cast<int>(floorf(uu)), v0 = static_cast<int>(floorf(vv));
  if (u0 > w - 2) u0 = w - 2 < 0 ? 0 : w - 2;
  if (v0 > h - 2) v0 = h - 2 < 0 ? 0 : h - 2;
  const int u1 = u0 + 1 < w ? u0 + 1 : u0, v1 = v0 + 1 < h ? v0 + 1 : v0;
  BilinearTaps t;
  t.i00 = v0 * w + u0;
  t.i01 = v0 * w + u1;
  t.i10 = v1 * w + u0;
  t.i11 = v1 * w + u1;
  t.a = uu - u0;
  t.b = vv - v0;
  return t;
}
NRSLAM_HD Float3 SampleAt(const Float3* img, const BilinearTaps& t) {
  const Float3 top = Lerp(img[t.i00], img[t.i01], t.a);
  const Float3 bot = Lerp(img[t.i10], img[t.i11], t.a);
  return Lerp(top, bot, t.b);
}
NRSLAM_HD Float3 SampleBilinear(const Float3* img, int w, int h, float u, float v) {
  return SampleAt(img, BilinearAt(w, h, u, v));
}

// Per pixel: BGR8 -> float colour, camera-frame normal from the depth map (central differences,
// facing the camera; zero when a neighbour has no depth or the depths jump beyond `band`).
struct PrepArgs {
  Pinhole K;
  const std::uint8_t* bgr = nullptr;
  const float* depth = nullptr;
  float dmin = 0, dmax = 0, band = 0;
  Float3* color = nullptr;
  Float3* normal = nullptr;
};
// (px - cx) / fx and (py - cy) / fy of PrepPixelAt: divided here; the CPU backend reads them from
// per-column / per-row tables of the same values.
struct PrepDivide {
  Pinhole K;
  NRSLAM_HD float qx(int px) const { return (px - K.cx) / K.fx; }
  NRSLAM_HD float qy(int py) const { return (py - K.cy) / K.fy; }
};

// Pixel (x, y), i = y * w + x.
template <typename Q>
NRSLAM_HD void PrepPixelAtQ(const PrepArgs& a, int x, int y, const Q& q) {
  const int w = a.K.w, h = a.K.h;
  const int i = y * w + x;
  a.color[i] = {static_cast<float>(a.bgr[3 * i]), static_cast<float>(a.bgr[3 * i + 1]),
                static_cast<float>(a.bgr[3 * i + 2])};
  Float3 n{0, 0, 0};
  const float d = a.depth[i];
  if (DepthValid(d, a.dmin, a.dmax) && x > 0 && y > 0 && x + 1 < w && y + 1 < h) {
    const float dl = a.depth[i - 1], dr = a.depth[i + 1], du = a.depth[i - w], dd = a.depth[i + w];
    if (DepthValid(dl, a.dmin, a.dmax) && DepthValid(dr, a.dmin, a.dmax) && DepthValid(du, a.dmin, a.dmax) &&
        DepthValid(dd, a.dmin, a.dmax) && fabsf(dl - d) < a.band && fabsf(dr - d) < a.band &&
        fabsf(du - d) < a.band && fabsf(dd - d) < a.band) {
      auto P = [&](int px, int py, float z) { return Float3{q.qx(px) * z, q.qy(py) * z, z}; };
      const Float3 gx = Sub(P(x + 1, y, dr), P(x - 1, y, dl));
      const Float3 gy = Sub(P(x, y + 1, dd), P(x, y - 1, du));
      n = Normalized(Cross(gy, gx));
      const Float3 c = P(x, y, d);
      if (Dot(n, c) > 0) n = Scale(n, -1.f);
    }
  }
  a.normal[i] = n;
}
NRSLAM_HD void PrepPixelAt(const PrepArgs& a, int x, int y) { PrepPixelAtQ(a, x, y, PrepDivide{a.K}); }
NRSLAM_HD void PrepPixel(const PrepArgs& a, int i) { PrepPixelAt(a, i % a.K.w, i / a.K.w); }

// Separable Gaussian, normalised by the kernel mass inside the image (a constant image stays
// constant up to the border).
struct BlurKernel {
  int radius = 0;
  float w[kMaxBlurRadius + 1] = {};
  float inv_mass = 1;  // 1 / (w[0] + 2 sum_{j>0} w[j])
};
template <typename T>
NRSLAM_HD T BlurZero();
template <>
NRSLAM_HD float BlurZero<float>() {
  return 0.f;
}
template <>
NRSLAM_HD Float3 BlurZero<Float3>() {
  return {0, 0, 0};
}
NRSLAM_HD float BlurMadd(float acc, float v, float w) { return acc + w * v; }
NRSLAM_HD Float3 BlurMadd(const Float3& acc, const Float3& v, float w) {
  return {acc.x + w * v.x, acc.y + w * v.y, acc.z + w * v.z};
}
NRSLAM_HD float BlurScale(float v, float s) { return v * s; }
NRSLAM_HD Float3 BlurScale(const Float3& v, float s) { return Scale(v, s); }

// horizontal = true: along x. Interior pixels take the unchecked loop; near the border the taps
// outside the image are skipped and the rest renormalised.
template <typename T>
NRSLAM_HD T BlurAt(const BlurKernel& k, const T* in, int w, int h, int i, bool horizontal) {
  const int x = i % w, y = i / w;
  const int c = horizontal ? x : y, n = horizontal ? w : h;
  const int step = horizontal ? 1 : w;
  T acc = BlurZero<T>();
  if (c - k.radius >= 0 && c + k.radius < n) {
    acc = BlurScale(in[i], k.w[0]);
    for (int j = 1; j <= k.radius; ++j) {
      acc = BlurMadd(acc, in[i - j * step], k.w[j]);
      acc = BlurMadd(acc, in[i + j * step], k.w[j]);
    }
    return BlurScale(acc, k.inv_mass);
  }
  float mass = 0;
  for (int j = -k.radius; j <= k.radius; ++j) {
    const int cc = c + j;
    if (cc < 0 || cc >= n) continue;
    const float wt = k.w[j < 0 ? -j : j];
    acc = BlurMadd(acc, in[i + j * step], wt);
    mass += wt;
  }
  return BlurScale(acc, 1.f / mass);
}

// Multi-band split: B_0 = I - L_0, B_1 = L_0 - L_1, B_2 = L_1 (in place over the low-pass images).
NRSLAM_HD void SplitBands(const Float3* img, Float3* l0_to_b1, Float3* l1_to_b2, Float3* b0, int i) {
  const Float3 I = img[i], l0 = l0_to_b1[i], l1 = l1_to_b2[i];
  b0[i] = Sub(I, l0);
  l0_to_b1[i] = Sub(l0, l1);
  l1_to_b2[i] = l1;
}

// ---- per point / per pixel steps of Integrate ---------------------------------------------------

struct MapPoints {  // SoA arrays of the template (backend memory)
  Float3* canon = nullptr;
  Float3* normal = nullptr;
  Float3* band0 = nullptr;
  Float3* band1 = nullptr;
  Float3* band2 = nullptr;
  float* cweight = nullptr;  // W^p (MBB) or the accumulated colour weight (linear)
  float* tweight = nullptr;  // TSDF weight
  float* radius = nullptr;   // footprint radius, metres
};

struct IntegrateArgs {
  Pinhole K;
  Rigid T_cw;  // world -> camera
  Rigid T_wc;  // camera -> world
  float dmin = 0, dmax = 0, trunc = 0, weight_cap = 0, cover2 = 0;
  bool border = true, multiband = true;
  std::size_t num_points = 0;
  const Float3* xw = nullptr;  // deformed world positions (or canon)
  MapPoints p;
  // per point work
  Float3* proj = nullptr;  // (u, v, z); z = 0 when not projected
  // per pixel
  const float* depth = nullptr;
  const Float3* normal_img = nullptr;  // camera frame
  const Float3* band_img[3] = {nullptr, nullptr, nullptr};  // linear: band_img[0] = colour
  std::uint64_t* zbuf = nullptr;
  std::uint8_t* state = nullptr;
  float* wmax = nullptr;
  const float* wsig[3] = {nullptr, nullptr, nullptr};
  std::int32_t* new_offset = nullptr;  // exclusive scan of the kPixNew flags
  std::size_t first_new = 0;           // index of the first new point
  std::size_t max_new = 0;             // new points beyond this are dropped
};

// Projects point i; returns the z-buffer key and pixel, or false.
NRSLAM_HD bool ProjectForZBuffer(const IntegrateArgs& a, std::size_t i, std::uint64_t* key, int* pixel) {
  Float3 uvz;
  if (!ProjectPoint(a.T_cw, a.K, a.xw[i], a.dmin, &uvz, pixel)) {
    a.proj[i] = {0, 0, 0};
    return false;
  }
  a.proj[i] = uvz;
  *key = DepthKey(uvz.z, static_cast<std::int32_t>(i));
  return true;
}

// Classifies pixel (x, y), i = y * w + x, and writes W_max (1 = the image beats the template here).
// merge_depth (optional): receives the sampled depth of a merged winner (MergeGeometry's Ds).
NRSLAM_HD void ClassifyPixelAt(const IntegrateArgs& a, int x, int y, float* merge_depth = nullptr) {
  const int w = a.K.w, h = a.K.h;
  const int i = y * w + x;
  const float D = a.depth[i];
  const bool has_depth = DepthValid(D, a.dmin, a.dmax);
  const float WI = BorderConfidence(static_cast<float>(x), static_cast<float>(y), w, h, a.border);
  const std::int32_t win = KeyIndex(a.zbuf[i]);
  std::uint8_t st = kPixNone;
  float WT = -1.f;  // template weight at this pixel; < 0 = no template
  if (win != kNoPoint) {
    const Float3 uvz = a.proj[win];
    if (!has_depth) {
      st = kPixNoDepth;
      WT = a.p.cweight[win];
    } else {
      const float Ds = SampleDepth(a.depth, w, h, uvz.x, uvz.y, a.dmin, a.dmax, a.trunc);
      const float sdf = Ds - uvz.z;
      if (fabsf(sdf) < a.trunc) {
        st = kPixMerge;
        WT = a.p.cweight[win];
        if (merge_depth) *merge_depth = Ds;
      } else if (sdf > 0) {
        st = kPixConflict;  // template point in front of the observed surface
        WT = a.p.cweight[win];
      }
      // sdf < -trunc: the winner lies behind the observed surface: not this surface.
    }
  }
  if (st == kPixNone && has_depth) {
    // Covered by a neighbour's winner on the same surface?
    float best = 1e30f;
    for (int dy = -1; dy <= 1; ++dy)
      for (int dx = -1; dx <= 1; ++dx) {
        const int xx = x + dx, yy = y + dy;
        if ((dx == 0 && dy == 0) || xx < 0 || yy < 0 || xx >= w || yy >= h) continue;
        const std::int32_t q = KeyIndex(a.zbuf[yy * w + xx]);
        if (q == kNoPoint) continue;
        const Float3 uvz = a.proj[q];
        const float du = uvz.x - x, dv = uvz.y - y, d2 = du * du + dv * dv;
        if (d2 <= a.cover2 && fabsf(D - uvz.z) < a.trunc && d2 < best) {
          best = d2;
          WT = a.p.cweight[q];
        }
      }
    st = best < 1e30f ? kPixCovered : kPixNew;
  }
  a.state[i] = st;
  if (a.wmax) a.wmax[i] = (st == kPixNone || st == kPixNew || WI > WT) ? 1.f : 0.f;
}
NRSLAM_HD void ClassifyPixel(const IntegrateArgs& a, int i) { ClassifyPixelAt(a, i % a.K.w, i / a.K.w); }

// Merges the geometry of point p, the winner of pixel i (projection uvz, sampled depth Ds): planar
// TSDF, normal, TSDF weight, footprint. Touches only point p's canon / normal / tweight / radius.
NRSLAM_HD void MergeGeometry(const IntegrateArgs& a, int i, std::int32_t p, const Float3& uvz, float Ds) {
  // Planar TSDF: move along the viewing ray to the weighted average of the signed distance.
  const Float3 xc = Apply(a.T_cw, a.xw[p]);
  const float wp = a.p.tweight[p];
  const float f = 1.f / (wp + 1.f);
  const Float3 delta_c = Scale(xc, (Ds / uvz.z - 1.f) * f);
  a.p.canon[p] = Add(a.p.canon[p], Rotate(a.T_wc, delta_c));
  const Float3 nobs = a.normal_img[i];
  if (Dot(nobs, nobs) > 0) {
    const Float3 nw = Rotate(a.T_wc, nobs);
    const Float3 nn = Normalized(Add(Scale(a.p.normal[p], wp), nw));
    if (Dot(nn, nn) > 0) a.p.normal[p] = nn;
  }
  a.p.tweight[p] = wp + 1.f < a.weight_cap ? wp + 1.f : a.weight_cap;
  const float footprint = Ds / a.K.fx;
  if (footprint < a.p.radius[p]) a.p.radius[p] = footprint;
}

// Merges the colour of point p, the winner of pixel i (projection uvz). Returns true when it changed.
NRSLAM_HD bool MergeColour(const IntegrateArgs& a, int i, std::int32_t p, const Float3& uvz) {
  const int w = a.K.w, h = a.K.h;
  const float WI = BorderConfidence(uvz.x, uvz.y, w, h, a.border);
  if (a.multiband) {
    bool changed = false;
    Float3* bands[3] = {a.p.band0, a.p.band1, a.p.band2};
    const BilinearTaps taps = BilinearAt(w, h, uvz.x, uvz.y);  // the same for the three bands
    for (int k = 0; k < 3; ++k) {
      const float Wk = a.wsig[k][i];
      if (Wk <= 0) continue;
      const Float3 bI = SampleAt(a.band_img[k], taps);
      bands[k][p] = Lerp(bands[k][p], bI, Wk);
      changed = true;
    }
    if (WI > a.p.cweight[p]) a.p.cweight[p] = WI;
    return changed;
  }
  const float wc = a.p.cweight[p];
  if (WI <= 0 || wc + WI <= 0) return false;
  const Float3 cI = SampleBilinear(a.band_img[0], w, h, uvz.x, uvz.y);
  a.p.band0[p] = Lerp(a.p.band0[p], cI, WI / (wc + WI));
  const float ws = wc + WI;
  a.p.cweight[p] = ws < a.weight_cap ? ws : a.weight_cap;
  return true;
}

// Merges the winner of pixel i (state kPixMerge). Returns true when its colour changed.
NRSLAM_HD bool MergePixel(const IntegrateArgs& a, int i) {
  if (a.state[i] != kPixMerge) return false;
  const std::int32_t p = KeyIndex(a.zbuf[i]);
  const Float3 uvz = a.proj[p];
  const float Ds = SampleDepth(a.depth, a.K.w, a.K.h, uvz.x, uvz.y, a.dmin, a.dmax, a.trunc);
  MergeGeometry(a, i, p, uvz, Ds);
  return MergeColour(a, i, p, uvz);
}

// Writes the new point of pixel i (state kPixNew) at first_new + new_offset[i] (world position;
// the canonical solve runs afterwards).
NRSLAM_HD void NewPointAt(const IntegrateArgs& a, int i) {
  if (a.state[i] != kPixNew) return;
  const std::size_t slot = static_cast<std::size_t>(a.new_offset[i]);
  if (slot >= a.max_new) return;
  const std::size_t p = a.first_new + slot;
  const int w = a.K.w, h = a.K.h;
  const int x = i % w, y = i / w;
  const float D = a.depth[i];
  const Float3 xc{(x - a.K.cx) / a.K.fx * D, (y - a.K.cy) / a.K.fy * D, D};
  a.p.canon[p] = Apply(a.T_wc, xc);
  Float3 n = a.normal_img[i];
  if (!(Dot(n, n) > 0)) n = Normalized(Scale(xc, -1.f));
  a.p.normal[p] = Normalized(Rotate(a.T_wc, n));
  const float WI = BorderConfidence(static_cast<float>(x), static_cast<float>(y), w, h, a.border);
  if (a.multiband) {
    a.p.band0[p] = a.band_img[0][i];
    a.p.band1[p] = a.band_img[1][i];
    a.p.band2[p] = a.band_img[2][i];
    a.p.cweight[p] = WI;
  } else {
    a.p.band0[p] = a.band_img[0][i];
    a.p.band1[p] = {0, 0, 0};
    a.p.band2[p] = {0, 0, 0};
    a.p.cweight[p] = WI > 1e-3f ? WI : 1e-3f;
  }
  a.p.tweight[p] = 1.f;
  a.p.radius[p] = D / a.K.fx;
}

// x0 <- xw - (warped - x0): one fixed-point step of x0 + sum w_i(x0) d_i = xw.
NRSLAM_HD void FixedPointStep(const Float3* xw, const Float3* warped, Float3* x0, std::size_t i) {
  x0[i] = Sub(xw[i], Sub(warped[i], x0[i]));
}

// ---- render -------------------------------------------------------------------------------------

struct RenderArgs {
  Pinhole K;
  Rigid T_cw;
  float dmin = 0, band = 0, splat_scale = 0, max_splat = 0;
  std::size_t num_points = 0;
  const Float3* xw = nullptr;
  const float* radius = nullptr;
  const Float3* band0 = nullptr;
  const Float3* band1 = nullptr;
  const Float3* band2 = nullptr;
  Float3* proj = nullptr;        // per point (u, v, z), z = 0 = not projected
  float* splat = nullptr;        // per point splat radius, pixels
  std::uint32_t* zmin = nullptr; // per pixel depth bits (0xffffffff = empty)
  std::uint64_t* best = nullptr; // per pixel (distance^2 bits, index)
  std::uint8_t* out_bgr = nullptr;
  float* out_depth = nullptr;
  std::int32_t* out_index = nullptr;
};

NRSLAM_HD bool RenderProject(const RenderArgs& a, std::size_t i, int* x0, int* x1, int* y0, int* y1) {
  const Float3 c = Apply(a.T_cw, a.xw[i]);
  if (!(c.z > a.dmin)) {
    a.proj[i] = {0, 0, 0};
    return false;
  }
  const float u = a.K.fx * c.x / c.z + a.K.cx, v = a.K.fy * c.y / c.z + a.K.cy;
  float r = a.splat_scale * a.radius[i] * a.K.fx / c.z;
  if (r < 0.7072f) r = 0.7072f;  // at least the nearest pixel
  if (r > a.max_splat) r = a.max_splat;
  const int ix0 = static_cast<int>(ceilf(u - r)), ix1 = static_cast<int>(floorf(u + r));
  const int iy0 = static_cast<int>(ceilf(v - r)), iy1 = static_cast<int>(floorf(v + r));
  if (ix1 < 0 || iy1 < 0 || ix0 >= a.K.w || iy0 >= a.K.h || !(u == u) || !(v == v)) {
    a.proj[i] = {0, 0, 0};
    return false;
  }
  a.proj[i] = {u, v, c.z};
  a.splat[i] = r;
  *x0 = ix0 < 0 ? 0 : ix0;
  *x1 = ix1 >= a.K.w ? a.K.w - 1 : ix1;
  *y0 = iy0 < 0 ? 0 : iy0;
  *y1 = iy1 >= a.K.h ? a.K.h - 1 : iy1;
  return true;
}

NRSLAM_HD std::uint32_t FloatBits(float f) {
  std::uint32_t b;
  memcpy(&b, &f, 4);
  return b;
}
NRSLAM_HD float BitsFloat(std::uint32_t b) {
  float f;
  memcpy(&f, &b, 4);
  return f;
}

NRSLAM_HD unsigned char ToByte(float v) {
  const float r = floorf(v + 0.5f);
  return static_cast<unsigned char>(r < 0 ? 0 : (r > 255 ? 255 : r));
}

NRSLAM_HD void RenderResolve(const RenderArgs& a, int i) {
  const std::int32_t p = KeyIndex(a.best[i]);
  if (p == kNoPoint) {
    a.out_bgr[3 * i] = a.out_bgr[3 * i + 1] = a.out_bgr[3 * i + 2] = 0;
    a.out_depth[i] = 0;
    a.out_index[i] = kNoPoint;
    return;
  }
  const Float3 c = Add(Add(a.band0[p], a.band1[p]), a.band2[p]);
  a.out_bgr[3 * i] = ToByte(c.x);
  a.out_bgr[3 * i + 1] = ToByte(c.y);
  a.out_bgr[3 * i + 2] = ToByte(c.z);
  a.out_depth[i] = a.proj[p].z;
  a.out_index[i] = p;
}

}  // namespace nrslam::kernels
