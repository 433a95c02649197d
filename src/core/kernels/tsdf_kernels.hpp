// Internal: element functions of the TSDF volume (integration of one voxel, marching-cubes
// vertices and cells), shared by the CPU and CUDA backends. POD arguments only, no Eigen.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>

#include "kernels/hd.hpp"
#include "nrslam/core/types.hpp"

namespace nrslam::kernels {

inline constexpr int kMaxChannels = 8;       // = kMaxVolumeChannels
inline constexpr int kMcMaxTriangles = 5;    // per cell, in the generated case table (as classic MC)

struct VolumeGrid {
  int nx = 0, ny = 0, nz = 0;
  float ox = 0, oy = 0, oz = 0;  // centre of voxel (0,0,0)
  float voxel = 0;
};

NRSLAM_HD Float3 VoxelCentre(const VolumeGrid& g, int x, int y, int z) {
  return {g.ox + g.voxel * static_cast<float>(x), g.oy + g.voxel * static_cast<float>(y),
          g.oz + g.voxel * static_cast<float>(z)};
}
NRSLAM_HD std::size_t VoxelIndex(const VolumeGrid& g, int x, int y, int z) {
  return static_cast<std::size_t>(x) + static_cast<std::size_t>(g.nx) * (static_cast<std::size_t>(y) + static_cast<std::size_t>(g.ny) * static_cast<std::size_t>(z));
}
// 32-bit divisions: volumes are limited to < 2^31 / 3 voxels (TsdfVolumeOptions::Validate), and a
// 64-bit division costs several times more on the CPU.
NRSLAM_HD void VoxelCoords(const VolumeGrid& g, std::size_t i, int* x, int* y, int* z) {
  const std::uint32_t ii = static_cast<std::uint32_t>(i);
  const std::uint32_t nx = static_cast<std::uint32_t>(g.nx);
  const std::uint32_t nxy = nx * static_cast<std::uint32_t>(g.ny);
  const std::uint32_t zz = ii / nxy;
  const std::uint32_t r = ii - zz * nxy;
  const std::uint32_t yy = r / nx;
  *z = static_cast<int>(zz);
  *y = static_cast<int>(yy);
  *x = static_cast<int>(r - yy * nx);
}

struct VolumeData {
  float* tsdf = nullptr;
  float* weight = nullptr;
  Float3* color = nullptr;
  float* channels = nullptr;  // channel-major: channels[c * num_voxels + i]
  int num_channels = 0;
  std::size_t num_voxels = 0;
};

// Per-frame arguments of the integration; images are dense (row stride = width).
struct IntegrateArgs {
  VolumeGrid grid;
  VolumeData vol;
  const Float3* warped = nullptr;  // S(x) per voxel; null = identity
  float R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};  // world -> camera, row-major
  float t[3] = {0, 0, 0};
  float fx = 0, fy = 0, cx = 0, cy = 0;
  int width = 0, height = 0;
  const float* depth = nullptr;
  const std::uint8_t* bgr = nullptr;  // may be null
  const float* thermal = nullptr;     // may be null
  int thermal_channel = -1;
  float trunc = 0;
  float max_weight = 0;
  float channel_max_weight = 0;  // cap of the weight the channel averages use (<= max_weight)
  float initial[kMaxChannels] = {};
};

// Updates voxel i; returns 0 (untouched), 1 (updated) or 2 (updated, first observation).
NRSLAM_HD int IntegrateVoxel(const IntegrateArgs& a, std::size_t i) {
  Float3 p;
  if (a.warped != nullptr) {
    p = a.warped[i];
  } else {
    int x, y, z;
    VoxelCoords(a.grid, i, &x, &y, &z);
    p = VoxelCentre(a.grid, x, y, z);
  }
  if (!IsFinite(p.x) || !IsFinite(p.y) || !IsFinite(p.z)) return 0;
  const float zc = a.R[6] * p.x + a.R[7] * p.y + a.R[8] * p.z + a.t[2];
  if (!(zc > 1e-6f)) return 0;
  const float xc = a.R[0] * p.x + a.R[1] * p.y + a.R[2] * p.z + a.t[0];
  const float yc = a.R[3] * p.x + a.R[4] * p.y + a.R[5] * p.z + a.t[1];
  const float u = a.fx * xc / zc + a.cx;
  const float v = a.fy * yc / zc + a.cy;
  if (!(u >= -0.5f && v >= -0.5f && u < static_cast<float>(a.width) - 0.5f && v < static_cast<float>(a.height) - 0.5f))
    return 0;
  int ui = static_cast<int>(u + 0.5f);
  int vi = static_cast<int>(v + 0.5f);
  if (ui >= a.width) ui = a.width - 1;
  if (vi >= a.height) vi = a.height - 1;
  const std::size_t pix = static_cast<std::size_t>(vi) * static_cast<std::size_t>(a.width) + static_cast<std::size_t>(ui);
  float d = a.depth[pix];
  if (!(d > 0.0f) || !IsFinite(d)) return 0;
  // Bilinear depth where the 4 pixels around (u, v) all have depth within the truncation distance of
  // each other (one surface); otherwise the nearest pixel's.
  {
    int u0 = static_cast<int>(floorf(u)), v0 = static_cast<int>(floorf(v));
    if (u0 >= 0 && v0 >= 0 && u0 + 1 < a.width && v0 + 1 < a.height) {
      const float* r0 = a.depth + static_cast<std::size_t>(v0) * static_cast<std::size_t>(a.width) + u0;
      const float* r1 = r0 + a.width;
      const float d00 = r0[0], d10 = r0[1], d01 = r1[0], d11 = r1[1];
      const float lo = fminf(fminf(d00, d10), fminf(d01, d11));
      const float hi = fmaxf(fmaxf(d00, d10), fmaxf(d01, d11));
      if (lo > 0.0f && IsFinite(hi) && hi - lo < a.trunc) {
        const float fu = u - static_cast<float>(u0), fv = v - static_cast<float>(v0);
        d = (1.0f - fv) * ((1.0f - fu) * d00 + fu * d10) + fv * ((1.0f - fu) * d01 + fu * d11);
      }
    }
  }
  const float sdf = d - zc;
  if (!(sdf < a.trunc && sdf > -a.trunc)) return 0;
  const float obs = sdf / a.trunc;
  const float w_old = a.vol.weight[i];
  const float w_new = w_old + 1.0f;
  const float inv = 1.0f / w_new;
  a.vol.tsdf[i] = (a.vol.tsdf[i] * w_old + obs) * inv;
  if (a.bgr != nullptr) {
    const std::uint8_t* c = a.bgr + 3 * pix;
    Float3 col = a.vol.color[i];
    col.x = (col.x * w_old + static_cast<float>(c[2])) * inv;
    col.y = (col.y * w_old + static_cast<float>(c[1])) * inv;
    col.z = (col.z * w_old + static_cast<float>(c[0])) * inv;
    a.vol.color[i] = col;
  }
  // The channels are averaged with their own, lower weight cap: a channel such as temperature
  // changes with time at a fixed canonical point, so old observations must fade.
  const float wc = w_old < a.channel_max_weight ? w_old : a.channel_max_weight;
  const float inv_c = 1.0f / (wc + 1.0f);
  for (int ch = 0; ch < a.vol.num_channels; ++ch) {
    float* val = a.vol.channels + static_cast<std::size_t>(ch) * a.vol.num_voxels + i;
    float meas = 0.0f;
    bool measured = false;
    if (ch == a.thermal_channel && a.thermal != nullptr) {
      meas = a.thermal[pix];
      measured = IsFinite(meas);
    }
    if (measured)
      *val = (*val * wc + meas) * inv_c;
    else if (w_old == 0.0f)
      *val = a.initial[ch];
  }
  a.vol.weight[i] = w_new < a.max_weight ? w_new : a.max_weight;
  return w_old == 0.0f ? 2 : 1;
}

// ---- marching cubes --------------------------------------------------------------------------
// Cube corner c = x + 2 y + 4 z. Edge e = 4 * axis + (bit of the next axis) + 2 * (bit of the one
// after), axes cyclic (x -> y -> z -> x); it runs from McEdgeCorner0(e) to McEdgeCorner0(e) + (1 << axis).

NRSLAM_HD int McEdgeAxis(int e) { return e >> 2; }
NRSLAM_HD int McEdgeCorner0(int e) {
  const int a = e >> 2;
  const int b = (a + 1) % 3, c = (a + 2) % 3;
  return ((e & 1) << b) | (((e >> 1) & 1) << c);
}

// The generated case table: count[case] triangles, edges[case][3 * t + k].
struct McTable {
  std::int8_t count[256];
  std::int8_t edges[256][3 * kMcMaxTriangles];
};

struct McArgs {
  VolumeGrid grid;
  const float* tsdf = nullptr;
  const float* weight = nullptr;
  const Float3* color = nullptr;
  const float* channels = nullptr;
  int num_channels = 0;
  std::size_t num_voxels = 0;
  float min_weight = 0.5f;
};

NRSLAM_HD bool McValid(const McArgs& a, std::size_t i) { return a.weight[i] >= a.min_weight; }

// Does the edge from voxel i along `axis` carry a vertex? (both ends observed, sign change)
NRSLAM_HD bool McEdgeHasVertex(const McArgs& a, int x, int y, int z, int axis) {
  const int n[3] = {a.grid.nx, a.grid.ny, a.grid.nz};
  int q[3] = {x, y, z};
  q[axis] += 1;
  if (q[axis] >= n[axis]) return false;
  const std::size_t i = VoxelIndex(a.grid, x, y, z);
  const std::size_t j = VoxelIndex(a.grid, q[0], q[1], q[2]);
  if (!McValid(a, i) || !McValid(a, j)) return false;
  return (a.tsdf[i] < 0.0f) != (a.tsdf[j] < 0.0f);
}

// Central-difference gradient of D at a grid point over observed neighbours (one-sided at the
// border of the observed region; 0 along an axis with no observed neighbour).
NRSLAM_HD Float3 McGradient(const McArgs& a, int x, int y, int z) {
  const int n[3] = {a.grid.nx, a.grid.ny, a.grid.nz};
  const int p[3] = {x, y, z};
  const std::size_t i = VoxelIndex(a.grid, x, y, z);
  float g[3] = {0, 0, 0};
  for (int ax = 0; ax < 3; ++ax) {
    int lo[3] = {p[0], p[1], p[2]}, hi[3] = {p[0], p[1], p[2]};
    lo[ax] -= 1;
    hi[ax] += 1;
    const bool has_lo = lo[ax] >= 0 && McValid(a, VoxelIndex(a.grid, lo[0], lo[1], lo[2]));
    const bool has_hi = hi[ax] < n[ax] && McValid(a, VoxelIndex(a.grid, hi[0], hi[1], hi[2]));
    const float c = a.tsdf[i];
    const float l = has_lo ? a.tsdf[VoxelIndex(a.grid, lo[0], lo[1], lo[2])] : c;
    const float h = has_hi ? a.tsdf[VoxelIndex(a.grid, hi[0], hi[1], hi[2])] : c;
    const int span = (has_lo ? 1 : 0) + (has_hi ? 1 : 0);
    g[ax] = span > 0 ? (h - l) / static_cast<float>(span) : 0.0f;
  }
  return {g[0], g[1], g[2]};
}

// The vertex on the edge from voxel (x,y,z) along `axis`: position, unit normal, colour and channels
// (channels written to ch_out[c * stride]).
NRSLAM_HD void McEdgeVertex(const McArgs& a, int x, int y, int z, int axis, Float3* pos, Float3* normal, Float3* col,
                            float* ch_out, std::size_t ch_stride) {
  int q[3] = {x, y, z};
  q[axis] += 1;
  const std::size_t i = VoxelIndex(a.grid, x, y, z);
  const std::size_t j = VoxelIndex(a.grid, q[0], q[1], q[2]);
  const float di = a.tsdf[i], dj = a.tsdf[j];
  const float den = di - dj;
  float t = den != 0.0f ? di / den : 0.5f;
  t = t < 0.0f ? 0.0f : (t > 1.0f ? 1.0f : t);
  const float s = 1.0f - t;
  const Float3 pi = VoxelCentre(a.grid, x, y, z);
  const Float3 pj = VoxelCentre(a.grid, q[0], q[1], q[2]);
  *pos = {s * pi.x + t * pj.x, s * pi.y + t * pj.y, s * pi.z + t * pj.z};
  const Float3 gi = McGradient(a, x, y, z);
  const Float3 gj = McGradient(a, q[0], q[1], q[2]);
  Float3 g{s * gi.x + t * gj.x, s * gi.y + t * gj.y, s * gi.z + t * gj.z};
  const float len2 = g.x * g.x + g.y * g.y + g.z * g.z;
  if (len2 > 1e-20f) {
    const float inv = 1.0f / sqrtf(len2);
    *normal = {g.x * inv, g.y * inv, g.z * inv};
  } else {
    // Along the edge, towards the positive end.
    const float sg = dj > di ? 1.0f : -1.0f;
    *normal = {axis == 0 ? sg : 0.0f, axis == 1 ? sg : 0.0f, axis == 2 ? sg : 0.0f};
  }
  const Float3 ci = a.color[i], cj = a.color[j];
  *col = {s * ci.x + t * cj.x, s * ci.y + t * cj.y, s * ci.z + t * cj.z};
  for (int c = 0; c < a.num_channels; ++c) {
    const float* chv = a.channels + static_cast<std::size_t>(c) * a.num_voxels;
    ch_out[static_cast<std::size_t>(c) * ch_stride] = s * chv[i] + t * chv[j];
  }
}

// Case index of the cell with lower corner (x,y,z) (bit c set: corner c has D < 0), or -1 when a
// corner is unobserved or the cell leaves the grid.
NRSLAM_HD int McCellCase(const McArgs& a, int x, int y, int z) {
  if (x + 1 >= a.grid.nx || y + 1 >= a.grid.ny || z + 1 >= a.grid.nz) return -1;
  int cube = 0;
  for (int c = 0; c < 8; ++c) {
    const std::size_t i = VoxelIndex(a.grid, x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1));
    if (!McValid(a, i)) return -1;
    if (a.tsdf[i] < 0.0f) cube |= 1 << c;
  }
  return cube;
}

// Index into the per-edge vertex-id array (3 per voxel) of cell edge e of the cell at (x,y,z).
NRSLAM_HD std::size_t McEdgeSlot(const VolumeGrid& g, int x, int y, int z, int e) {
  const int c0 = McEdgeCorner0(e);
  return 3 * VoxelIndex(g, x + (c0 & 1), y + ((c0 >> 1) & 1), z + ((c0 >> 2) & 1)) + static_cast<std::size_t>(McEdgeAxis(e));
}

// Kuhn-tetrahedron linear interpolation of 8 cube corner values (index x + 2y + 4z) at local
// coordinates (u, v, w) in [0,1]^3: sort the coordinates, u_a >= u_b >= u_c; the tetrahedron is
// 0, e_a, e_a + e_b, 7 and the shape functions are 1 - u_a, u_a - u_b, u_b - u_c, u_c.
NRSLAM_HD float KuhnInterpolate(const float* corner, float u, float v, float w) {
  float val[3] = {u, v, w};
  int ax[3] = {0, 1, 2};
  // sort descending (ties keep the lower axis first: a consistent choice on shared faces)
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2 - i; ++j)
      if (val[ax[j]] < val[ax[j + 1]]) {
        const int tmp = ax[j];
        ax[j] = ax[j + 1];
        ax[j + 1] = tmp;
      }
  const int c1 = 1 << ax[0];
  const int c2 = c1 | (1 << ax[1]);
  const float a0 = val[ax[0]], a1 = val[ax[1]], a2 = val[ax[2]];
  return (1.0f - a0) * corner[0] + (a0 - a1) * corner[c1] + (a1 - a2) * corner[c2] + a2 * corner[7];
}

}  // namespace nrslam::kernels
