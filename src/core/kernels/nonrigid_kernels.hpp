// Element functions of the volumetric non-rigid tracker: grid-field lookups and warps, projective
// ICP terms, dense association, and the residuals / Jacobian products of the non-rigid energy.
// Shared by src/backends/cpu (TBB loops) and src/backends/cuda (kernels). POD types only.
#pragma once

#include <cmath>
#include <cstdint>

#include "kernels/hd.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/volumetric/nonrigid_types.hpp"

namespace nrslam::kernels {

// ---- small vector / quaternion math -------------------------------------------------------------
NRSLAM_HD Float3 Add3(const Float3& a, const Float3& b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
NRSLAM_HD Float3 Sub3(const Float3& a, const Float3& b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
NRSLAM_HD Float3 Scale3(const Float3& a, float s) { return {a.x * s, a.y * s, a.z * s}; }
NRSLAM_HD float Dot3(const Float3& a, const Float3& b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
NRSLAM_HD Float3 Cross3(const Float3& a, const Float3& b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
NRSLAM_HD float Norm3(const Float3& a) { return sqrtf(Dot3(a, a)); }
NRSLAM_HD bool Finite3(const Float3& a) { return IsFinite(a.x) && IsFinite(a.y) && IsFinite(a.z); }

// Row-major 3x3 times vector, and its transpose.
NRSLAM_HD Float3 MatVec(const float* R, const Float3& v) {
  return {R[0] * v.x + R[1] * v.y + R[2] * v.z, R[3] * v.x + R[4] * v.y + R[5] * v.z,
          R[6] * v.x + R[7] * v.y + R[8] * v.z};
}
NRSLAM_HD Float3 MatTVec(const float* R, const Float3& v) {
  return {R[0] * v.x + R[3] * v.y + R[6] * v.z, R[1] * v.x + R[4] * v.y + R[7] * v.z,
          R[2] * v.x + R[5] * v.y + R[8] * v.z};
}

NRSLAM_HD Float3 QuatRotate(const Quat4& q, const Float3& v) {
  // v + 2 w (u x v) + 2 u x (u x v)
  const Float3 u{q.x, q.y, q.z};
  const Float3 c = Cross3(u, v);
  const Float3 cc = Cross3(u, c);
  return {v.x + 2.f * (q.w * c.x + cc.x), v.y + 2.f * (q.w * c.y + cc.y), v.z + 2.f * (q.w * c.z + cc.z)};
}
NRSLAM_HD Quat4 QuatMul(const Quat4& a, const Quat4& b) {
  return {a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z, a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
          a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x, a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w};
}
NRSLAM_HD Quat4 QuatNormalize(const Quat4& q) {
  const float n2 = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
  if (!(n2 > 0.f)) return Quat4{};
  const float inv = 1.f / sqrtf(n2);
  return {q.w * inv, q.x * inv, q.y * inv, q.z * inv};
}
// exp of a rotation vector.
NRSLAM_HD Quat4 QuatExp(const Float3& w) {
  const float th = Norm3(w);
  if (th < 1e-8f) return QuatNormalize(Quat4{1.f, 0.5f * w.x, 0.5f * w.y, 0.5f * w.z});
  const float s = sinf(0.5f * th) / th;
  return {cosf(0.5f * th), w.x * s, w.y * s, w.z * s};
}

// ---- the grid field ---------------------------------------------------------------------------
struct GridView {
  const std::int32_t* index = nullptr;  // nx * ny * nz lattice -> node, -1 inactive
  int nx = 0, ny = 0, nz = 0;
  float ox = 0, oy = 0, oz = 0;         // lattice origin (bounds_min)
  float spacing = 0, inv_spacing = 0;
  const Float3* rest = nullptr;         // g_i
  const Float3* pos = nullptr;          // t_i
  const Quat4* rot = nullptr;           // R_i
  float R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};  // global motion, row-major
  float t[3] = {0, 0, 0};
};

// Corners of x's cell, slot c = dx + 2 dy + 4 dz, node index or -1; trilinear weights in w.
// Returns the number of active corners; -1 when x lies outside the lattice.
NRSLAM_HD int CellCorners(const GridView& g, const Float3& x, std::int32_t* ids, float* w) {
  const float fx = (x.x - g.ox) * g.inv_spacing, fy = (x.y - g.oy) * g.inv_spacing, fz = (x.z - g.oz) * g.inv_spacing;
  if (!(fx >= 0.f && fy >= 0.f && fz >= 0.f)) return -1;
  int ix = static_cast<int>(floorf(fx)), iy = static_cast<int>(floorf(fy)), iz = static_cast<int>(floorf(fz));
  if (ix > g.nx - 1 || iy > g.ny - 1 || iz > g.nz - 1) return -1;
  // Points on the upper faces belong to the last cell.
  if (ix == g.nx - 1) ix = g.nx - 2;
  if (iy == g.ny - 1) iy = g.ny - 2;
  if (iz == g.nz - 1) iz = g.nz - 2;
  if (ix < 0 || iy < 0 || iz < 0) return -1;
  const float ax = fx - ix, ay = fy - iy, az = fz - iz;
  int active = 0;
  for (int c = 0; c < 8; ++c) {
    const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
    const std::int64_t li = (static_cast<std::int64_t>(iz + dz) * g.ny + (iy + dy)) * g.nx + (ix + dx);
    ids[c] = g.index[li];
    w[c] = (dx ? ax : 1.f - ax) * (dy ? ay : 1.f - ay) * (dz ? az : 1.f - az);
    if (ids[c] >= 0) ++active;
  }
  return active;
}

// Rest position of lattice corner c of x's cell (for inactive corners).
NRSLAM_HD Float3 CornerRest(const GridView& g, const Float3& x, int c) {
  const float fx = (x.x - g.ox) * g.inv_spacing, fy = (x.y - g.oy) * g.inv_spacing, fz = (x.z - g.oz) * g.inv_spacing;
  int ix = static_cast<int>(floorf(fx)), iy = static_cast<int>(floorf(fy)), iz = static_cast<int>(floorf(fz));
  if (ix == g.nx - 1) ix = g.nx - 2;
  if (iy == g.ny - 1) iy = g.ny - 2;
  if (iz == g.nz - 1) iz = g.nz - 2;
  return {g.ox + (ix + (c & 1)) * g.spacing, g.oy + (iy + ((c >> 1) & 1)) * g.spacing,
          g.oz + (iz + ((c >> 2) & 1)) * g.spacing};
}

// S(x) and the moved normal. Returns 0 complete cell, 1 partial, 2 uncovered (rigid).
NRSLAM_HD int FieldApply(const GridView& g, const Float3& x, const Float3* n, Float3* out_p, Float3* out_n) {
  std::int32_t ids[8];
  float w[8];
  const int active = CellCorners(g, x, ids, w);
  Float3 local = x;
  Quat4 q{};
  int code = 2;
  if (active > 0) {
    Float3 mean_disp{0, 0, 0};
    for (int c = 0; c < 8; ++c)
      if (ids[c] >= 0) mean_disp = Add3(mean_disp, Sub3(g.pos[ids[c]], g.rest[ids[c]]));
    mean_disp = Scale3(mean_disp, 1.f / static_cast<float>(active));
    Float3 s{0, 0, 0};
    Quat4 qs{0, 0, 0, 0};
    int ref = -1;
    for (int c = 0; c < 8; ++c) {
      if (ids[c] >= 0) {
        s = Add3(s, Scale3(g.pos[ids[c]], w[c]));
        const Quat4 qc = g.rot[ids[c]];
        float sw = w[c];
        if (ref < 0) {
          ref = ids[c];
        } else {
          const Quat4 q0 = g.rot[ref];
          if (qc.w * q0.w + qc.x * q0.x + qc.y * q0.y + qc.z * q0.z < 0.f) sw = -sw;
        }
        qs.w += sw * qc.w; qs.x += sw * qc.x; qs.y += sw * qc.y; qs.z += sw * qc.z;
      } else {
        s = Add3(s, Scale3(Add3(CornerRest(g, x, c), mean_disp), w[c]));
      }
    }
    local = s;
    const float n2 = qs.w * qs.w + qs.x * qs.x + qs.y * qs.y + qs.z * qs.z;
    q = n2 > 1e-12f ? QuatNormalize(qs) : (ref >= 0 ? g.rot[ref] : Quat4{});
    code = active == 8 ? 0 : 1;
  }
  const Float3 gp = MatVec(g.R, local);
  *out_p = {gp.x + g.t[0], gp.y + g.t[1], gp.z + g.t[2]};
  if (n != nullptr && out_n != nullptr) {
    Float3 m = MatVec(g.R, QuatRotate(q, *n));
    const float len = Norm3(m);
    *out_n = len > 0.f ? Scale3(m, 1.f / len) : m;
  }
  return code;
}

// ---- depth maps -------------------------------------------------------------------------------
struct DepthView {
  const float* depth = nullptr;
  int width = 0, height = 0;
  float fx = 0, fy = 0, cx = 0, cy = 0;
  float min_depth = 0, max_depth = 0;
};

NRSLAM_HD bool ValidDepth(const DepthView& d, float z) { return z == z && z > d.min_depth && z < d.max_depth; }
NRSLAM_HD Float3 Unproject(const DepthView& d, int u, int v, float z) {
  return {(static_cast<float>(u) - d.cx) / d.fx * z, (static_cast<float>(v) - d.cy) / d.fy * z, z};
}
// Nearest pixel of a camera-frame point; false when behind the camera or off the image.
NRSLAM_HD bool ProjectNearest(const DepthView& d, const Float3& p, int* u, int* v) {
  if (!(p.z > 1e-6f)) return false;
  const float fu = d.fx * p.x / p.z + d.cx, fv = d.fy * p.y / p.z + d.cy;
  if (!(fu >= -0.5f && fv >= -0.5f && fu < d.width - 0.5f && fv < d.height - 0.5f)) return false;
  *u = static_cast<int>(floorf(fu + 0.5f));
  *v = static_cast<int>(floorf(fv + 0.5f));
  if (*u >= d.width) *u = d.width - 1;
  if (*v >= d.height) *v = d.height - 1;
  return true;
}

// One pixel of the next pyramid level: the mean of the valid pixels of the 2x2 block that lie
// within max_jump of the block's nearest valid depth (0 when none).
NRSLAM_HD float DownsamplePixel(const float* src, int sw, int sh, int u, int v, float min_d, float max_d, float max_jump) {
  float vals[4];
  int n = 0;
  float zmin = 3.4e38f;
  for (int j = 0; j < 2; ++j)
    for (int i = 0; i < 2; ++i) {
      const int x = 2 * u + i, y = 2 * v + j;
      if (x >= sw || y >= sh) continue;
      const float z = src[static_cast<std::int64_t>(y) * sw + x];
      if (z == z && z > min_d && z < max_d) {
        vals[n++] = z;
        if (z < zmin) zmin = z;
      }
    }
  float s = 0.f;
  int m = 0;
  for (int i = 0; i < n; ++i)
    if (vals[i] - zmin <= max_jump) {
      s += vals[i];
      ++m;
    }
  return m > 0 ? s / static_cast<float>(m) : 0.f;
}

// Unit normal of the depth map at (u, v) by central differences (one-sided at borders), facing the
// camera; false when a needed neighbour is invalid or jumps by more than max_jump.
NRSLAM_HD bool DepthNormal(const DepthView& d, int u, int v, float max_jump, Float3* n) {
  const float z = d.depth[static_cast<std::int64_t>(v) * d.width + u];
  if (!ValidDepth(d, z)) return false;
  const int u0 = u > 0 ? u - 1 : u, u1 = u < d.width - 1 ? u + 1 : u;
  const int v0 = v > 0 ? v - 1 : v, v1 = v < d.height - 1 ? v + 1 : v;
  if (u0 == u1 || v0 == v1) return false;
  const float zu0 = d.depth[static_cast<std::int64_t>(v) * d.width + u0], zu1 = d.depth[static_cast<std::int64_t>(v) * d.width + u1];
  const float zv0 = d.depth[static_cast<std::int64_t>(v0) * d.width + u], zv1 = d.depth[static_cast<std::int64_t>(v1) * d.width + u];
  if (!ValidDepth(d, zu0) || !ValidDepth(d, zu1) || !ValidDepth(d, zv0) || !ValidDepth(d, zv1)) return false;
  if (fabsf(zu0 - z) > max_jump || fabsf(zu1 - z) > max_jump || fabsf(zv0 - z) > max_jump || fabsf(zv1 - z) > max_jump)
    return false;
  const Float3 a = Sub3(Unproject(d, u1, v, zu1), Unproject(d, u0, v, zu0));
  const Float3 b = Sub3(Unproject(d, u, v1, zv1), Unproject(d, u, v0, zv0));
  Float3 c = Cross3(a, b);
  const float len = Norm3(c);
  if (!(len > 0.f)) return false;
  c = Scale3(c, 1.f / len);
  const Float3 p = Unproject(d, u, v, z);
  if (Dot3(c, p) > 0.f) c = Scale3(c, -1.f);
  *n = c;
  return true;
}

// ---- projective ICP ---------------------------------------------------------------------------
inline constexpr int kIcpSums = 29;  // 21 upper JtJ, 6 Jtr, sum r^2, count

struct IcpArgs {
  DepthView depth;
  const Float3* points = nullptr;
  const Float3* normals = nullptr;
  std::int64_t num_points = 0;
  int stride = 1;                // read every stride-th point
  float R[9];
  float t[3];
  float max_distance = 0;
  float cos_max_view = 0;
};

// The pair of model point i, or false. J = [n_c ; p_c x n_c] (translation, rotation), r = n_c.(p_c - q).
NRSLAM_HD bool IcpTerm(const IcpArgs& a, std::int64_t i, float* J, float* r) {
  const Float3 p = a.points[i], n = a.normals[i];
  if (!Finite3(p) || !Finite3(n)) return false;
  const Float3 rp = MatVec(a.R, p);
  const Float3 pc{rp.x + a.t[0], rp.y + a.t[1], rp.z + a.t[2]};
  const Float3 nc = MatVec(a.R, n);
  int u, v;
  if (!ProjectNearest(a.depth, pc, &u, &v)) return false;
  const float z = a.depth.depth[static_cast<std::int64_t>(v) * a.depth.width + u];
  if (!ValidDepth(a.depth, z)) return false;
  const Float3 q = Unproject(a.depth, u, v, z);
  const Float3 e = Sub3(pc, q);
  if (Dot3(e, e) > a.max_distance * a.max_distance) return false;
  const float len = Norm3(pc);
  if (!(len > 0.f) || -Dot3(nc, pc) / len < a.cos_max_view) return false;
  const Float3 c = Cross3(pc, nc);
  J[0] = nc.x; J[1] = nc.y; J[2] = nc.z; J[3] = c.x; J[4] = c.y; J[5] = c.z;
  *r = Dot3(nc, e);
  return true;
}

// Adds a pair to the 29 sums (double on the CPU, float/double on the device: the caller's type).
template <typename T>
NRSLAM_HD void IcpAccumulate(const float* J, float r, T* s) {
  int k = 0;
  for (int i = 0; i < 6; ++i)
    for (int j = i; j < 6; ++j) s[k++] += static_cast<T>(J[i]) * static_cast<T>(J[j]);
  for (int i = 0; i < 6; ++i) s[21 + i] += static_cast<T>(J[i]) * static_cast<T>(r);
  s[27] += static_cast<T>(r) * static_cast<T>(r);
  s[28] += static_cast<T>(1);
}

// ---- dense association ------------------------------------------------------------------------
struct AssocArgs {
  DepthView depth;
  const Float3* points = nullptr;
  const Float3* normals = nullptr;
  std::int64_t num_points = 0;
  float R[9];                    // model -> camera
  float t[3];
  float max_distance = 0, cos_max_normal = 0, cos_max_view = 0, max_jump = 0;
  bool confidence = false;
  DenseMatch* out = nullptr;
};

// 0 kept, 1 no depth/normal, 2 distance, 3 normal angle, 4 view angle.
NRSLAM_HD int AssociateSample(const AssocArgs& a, std::int64_t i) {
  DenseMatch m;
  m.weight = 0.f;
  a.out[i] = m;
  const Float3 p = a.points[i], n = a.normals[i];
  if (!Finite3(p) || !Finite3(n)) return 1;
  const Float3 rp = MatVec(a.R, p);
  const Float3 pc{rp.x + a.t[0], rp.y + a.t[1], rp.z + a.t[2]};
  const Float3 nc = MatVec(a.R, n);
  int u, v;
  if (!ProjectNearest(a.depth, pc, &u, &v)) return 1;
  const float z = a.depth.depth[static_cast<std::int64_t>(v) * a.depth.width + u];
  if (!ValidDepth(a.depth, z)) return 1;
  Float3 nq;
  if (!DepthNormal(a.depth, u, v, a.max_jump, &nq)) return 1;
  const Float3 q = Unproject(a.depth, u, v, z);
  const Float3 e = Sub3(pc, q);
  const float d2 = Dot3(e, e);
  if (d2 > a.max_distance * a.max_distance) return 2;
  const float nlen = Norm3(nc);
  const float cn = nlen > 0.f ? Dot3(nc, nq) / nlen : -1.f;
  if (cn < a.cos_max_normal) return 3;
  const float qlen = Norm3(q);
  if (-Dot3(nq, q) / qlen < a.cos_max_view) return 4;
  // Back to the model frame: x = R^T (x_c - t).
  const Float3 qm = MatTVec(a.R, Float3{q.x - a.t[0], q.y - a.t[1], q.z - a.t[2]});
  m.target = qm;
  m.normal = MatTVec(a.R, nq);
  m.weight = a.confidence ? (1.f - d2 / (a.max_distance * a.max_distance)) * (cn > 0.f ? cn : 0.f) : 1.f;
  if (a.confidence && !(m.weight > 0.f)) m.weight = 1e-6f;
  a.out[i] = m;
  return 0;
}

// ---- the non-rigid energy ---------------------------------------------------------------------
// A data term (dense or sparse) on a complete cell: residuals sp * m.(S(x) - q) and spp * (S(x) - q)
// with S(x) = R sum_c alpha_c t_c + t.
struct DataTerm {
  std::int32_t node[8];
  float alpha[8];
  Float3 target;
  Float3 normal;     // world (target) normal; ignored when sp = 0
  float sp2 = 0;     // squared weight of the point-to-plane residual
  float spp2 = 0;    // squared weight of the point-to-point residual
};

struct ArapEdgeT {
  std::int32_t i = 0, j = 0;  // directed: uses R_i
};

struct EnergyView {
  std::int32_t num_nodes = 0;
  const Float3* rest = nullptr;
  const Float3* pos = nullptr;
  const Quat4* rot = nullptr;
  const Float3* anchor = nullptr;   // t_i^0 of E_con
  std::int64_t num_terms = 0;
  const DataTerm* terms = nullptr;
  std::int64_t num_edges = 0;
  const ArapEdgeT* edges = nullptr;
  float w_reg = 0, w_con = 0;
  float R[9];
  float t[3];
};

NRSLAM_HD Float3 TermError(const EnergyView& v, const DataTerm& d) {
  Float3 s{0, 0, 0};
  for (int c = 0; c < 8; ++c) s = Add3(s, Scale3(v.pos[d.node[c]], d.alpha[c]));
  const Float3 g = MatVec(v.R, s);
  return {g.x + v.t[0] - d.target.x, g.y + v.t[1] - d.target.y, g.z + v.t[2] - d.target.z};
}
NRSLAM_HD float TermCost(const EnergyView& v, const DataTerm& d) {
  const Float3 e = TermError(v, d);
  const float pl = Dot3(d.normal, e);
  return d.sp2 * pl * pl + d.spp2 * Dot3(e, e);
}
// The node-space gradient direction of the term: J_t^T r for node c is alpha_c * G.
NRSLAM_HD Float3 TermGradient(const EnergyView& v, const DataTerm& d) {
  const Float3 e = TermError(v, d);
  const Float3 we = Add3(Scale3(d.normal, d.sp2 * Dot3(d.normal, e)), Scale3(e, d.spp2));
  return MatTVec(v.R, we);
}
// (J^T J p) for a term, before the alpha_c factor of each node: with u = sum alpha_c p_tc,
// R^T (sp2 (m . R u) m + spp2 R u) = sp2 (m' . u) m' + spp2 u, m' = R^T m.
NRSLAM_HD Float3 TermJtJ(const EnergyView& v, const DataTerm& d, const float* p) {
  Float3 u{0, 0, 0};
  for (int c = 0; c < 8; ++c) {
    const float* pc = p + 6 * d.node[c];
    u.x += d.alpha[c] * pc[0];
    u.y += d.alpha[c] * pc[1];
    u.z += d.alpha[c] * pc[2];
  }
  const Float3 mp = MatTVec(v.R, d.normal);
  return Add3(Scale3(mp, d.sp2 * Dot3(mp, u)), Scale3(u, d.spp2));
}
NRSLAM_HD Float3 TermDiag(const EnergyView& v, const DataTerm& d) {
  const Float3 mp = MatTVec(v.R, d.normal);
  return {d.sp2 * mp.x * mp.x + d.spp2, d.sp2 * mp.y * mp.y + d.spp2, d.sp2 * mp.z * mp.z + d.spp2};
}

// ARAP directed edge: r = (t_i - t_j) - R_i (g_i - g_j); J: t_i I, t_j -I, w_i [e]x with e = R_i d.
NRSLAM_HD Float3 EdgeResidual(const EnergyView& v, const ArapEdgeT& a, Float3* e_out) {
  const Float3 d = Sub3(v.rest[a.i], v.rest[a.j]);
  const Float3 e = QuatRotate(v.rot[a.i], d);
  if (e_out) *e_out = e;
  return Sub3(Sub3(v.pos[a.i], v.pos[a.j]), e);
}
NRSLAM_HD float EdgeCost(const EnergyView& v, const ArapEdgeT& a) {
  const Float3 r = EdgeResidual(v, a, nullptr);
  return v.w_reg * Dot3(r, r);
}

// Scatter helpers: `add(float* address, float value)`.
template <typename AddF>
NRSLAM_HD void AddVec3(AddF& add, float* base, const Float3& val) {
  add(base + 0, val.x);
  add(base + 1, val.y);
  add(base + 2, val.z);
}

// g += J^T r and diag += diag(J^T J) of one data term.
template <typename AddF>
NRSLAM_HD void TermGradDiag(const EnergyView& v, const DataTerm& d, float* g, float* diag, AddF& add) {
  const Float3 G = TermGradient(v, d);
  const Float3 D = TermDiag(v, d);
  for (int c = 0; c < 8; ++c) {
    const float a = d.alpha[c];
    AddVec3(add, g + 6 * d.node[c], Scale3(G, a));
    AddVec3(add, diag + 6 * d.node[c], Scale3(D, a * a));
  }
}
template <typename AddF>
NRSLAM_HD void TermApply(const EnergyView& v, const DataTerm& d, const float* p, float* q, AddF& add) {
  const Float3 z = TermJtJ(v, d, p);
  for (int c = 0; c < 8; ++c) AddVec3(add, q + 6 * d.node[c], Scale3(z, d.alpha[c]));
}
template <typename AddF>
NRSLAM_HD void EdgeGradDiag(const EnergyView& v, const ArapEdgeT& a, float* g, float* diag, AddF& add) {
  Float3 e;
  const Float3 r = Scale3(EdgeResidual(v, a, &e), v.w_reg);
  AddVec3(add, g + 6 * a.i, r);
  AddVec3(add, g + 6 * a.j, Scale3(r, -1.f));
  AddVec3(add, g + 6 * a.i + 3, Cross3(r, e));  // [e]x^T r = r x e
  const float w = v.w_reg;
  AddVec3(add, diag + 6 * a.i, Float3{w, w, w});
  AddVec3(add, diag + 6 * a.j, Float3{w, w, w});
  const float e2 = Dot3(e, e);
  AddVec3(add, diag + 6 * a.i + 3, Float3{w * (e2 - e.x * e.x), w * (e2 - e.y * e.y), w * (e2 - e.z * e.z)});
}
template <typename AddF>
NRSLAM_HD void EdgeApply(const EnergyView& v, const ArapEdgeT& a, const float* p, float* q, AddF& add) {
  const Float3 d = Sub3(v.rest[a.i], v.rest[a.j]);
  const Float3 e = QuatRotate(v.rot[a.i], d);
  const float* pi = p + 6 * a.i;
  const float* pj = p + 6 * a.j;
  const Float3 u = Add3(Sub3(Float3{pi[0], pi[1], pi[2]}, Float3{pj[0], pj[1], pj[2]}),
                        Cross3(e, Float3{pi[3], pi[4], pi[5]}));
  const Float3 wu = Scale3(u, v.w_reg);
  AddVec3(add, q + 6 * a.i, wu);
  AddVec3(add, q + 6 * a.j, Scale3(wu, -1.f));
  AddVec3(add, q + 6 * a.i + 3, Cross3(wu, e));
}

// Per node (no scatter): E_con gradient/diag/apply and the state update.
NRSLAM_HD float ConCost(const EnergyView& v, int i) {
  const Float3 r = Sub3(v.pos[i], v.anchor[i]);
  return v.w_con * Dot3(r, r);
}
NRSLAM_HD void ConGradDiag(const EnergyView& v, int i, float* g, float* diag) {
  const Float3 r = Sub3(v.pos[i], v.anchor[i]);
  g[6 * i + 0] += v.w_con * r.x; g[6 * i + 1] += v.w_con * r.y; g[6 * i + 2] += v.w_con * r.z;
  diag[6 * i + 0] += v.w_con; diag[6 * i + 1] += v.w_con; diag[6 * i + 2] += v.w_con;
}
NRSLAM_HD void ConApply(const EnergyView& v, int i, const float* p, float* q) {
  for (int c = 0; c < 3; ++c) q[6 * i + c] += v.w_con * p[6 * i + c];
}
// t_i + dt, exp(dw) R_i.
NRSLAM_HD void NodeUpdate(const Float3& pos, const Quat4& rot, const float* delta, Float3* out_pos, Quat4* out_rot) {
  *out_pos = {pos.x + delta[0], pos.y + delta[1], pos.z + delta[2]};
  *out_rot = QuatNormalize(QuatMul(QuatExp(Float3{delta[3], delta[4], delta[5]}), rot));
}

// Builds the data term of a dense sample; false when rejected or its cell is incomplete (*incomplete set).
NRSLAM_HD bool MakeDenseTerm(const GridView& g, const Float3& x, const DenseMatch& m, float w_plane2, float w_point2,
                             DataTerm* out, bool* incomplete) {
  *incomplete = false;
  if (!(m.weight > 0.f) || !Finite3(x) || !Finite3(m.target) || !Finite3(m.normal)) return false;
  const int active = CellCorners(g, x, out->node, out->alpha);
  if (active != 8) {
    *incomplete = true;
    return false;
  }
  out->target = m.target;
  out->normal = m.normal;
  out->sp2 = w_plane2 * m.weight;
  out->spp2 = w_point2 * m.weight;
  return true;
}

// Prolongation of a hierarchy level: fine node -> 8 coarse nodes with trilinear weights.
struct ProlongEntry {
  std::int32_t coarse[8];
  float w[8];
};

}  // namespace nrslam::kernels
