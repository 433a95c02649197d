// Element functions of the deformation graph: spatial-hash k-NN, skinning weights, warps.
// Shared by src/backends/cpu (TBB loops) and src/backends/cuda (kernels). POD types only.
#pragma once

#include <cmath>
#include <cstdint>

#include "kernels/hd.hpp"
#include "nrslam/core/types.hpp"

namespace nrslam::kernels {

inline constexpr int kMaxK = 16;  // = kMaxNodesPerPoint of the public API

// Spatial hash over node positions: cell (ix, iy, iz) -> bucket; bucket b holds
// items[start[b] .. start[b+1]). Several cells may share a bucket; queries deduplicate.
struct NodeGridView {
  const Float3* nodes = nullptr;
  const std::int32_t* bucket_start = nullptr;  // table_size + 1
  const std::int32_t* bucket_items = nullptr;  // node indices
  std::uint32_t table_mask = 0;                // table_size - 1 (a power of two)
  float cell = 0;                              // cell edge, metres
  float inv_cell = 0;
};

// A conservative set of grid cells (hashed; a collision only marks more): points whose cell is not
// marked are skipped by a filtered skinning update.
struct CellFilterView {
  const std::uint8_t* marked = nullptr;  // mask + 1 entries; null = no filter
  std::uint32_t mask = 0;
  float inv_cell = 0;
};

NRSLAM_HD std::uint32_t HashCell(int ix, int iy, int iz, std::uint32_t mask) {
  const std::uint32_t h = static_cast<std::uint32_t>(ix) * 73856093u ^
                          static_cast<std::uint32_t>(iy) * 19349663u ^
                          static_cast<std::uint32_t>(iz) * 83492791u;
  return h & mask;
}

NRSLAM_HD int CellCoord(float v, float inv_cell) { return static_cast<int>(floorf(v * inv_cell)); }

NRSLAM_HD bool CellMarked(const CellFilterView& f, const Float3& p) {
  return f.marked[HashCell(CellCoord(p.x, f.inv_cell), CellCoord(p.y, f.inv_cell), CellCoord(p.z, f.inv_cell),
                           f.mask)] != 0;
}

NRSLAM_HD float Dist2(const Float3& a, const Float3& b) {
  const float dx = a.x - b.x, dy = a.y - b.y, dz = a.z - b.z;
  return dx * dx + dy * dy + dz * dz;
}

// Inserts (d2, id) into the ascending list (d2s, ids) of length *count <= k; ties go to the
// smaller id so that both backends agree. Duplicates (same id) are ignored.
NRSLAM_HD void InsertSorted(float d2, std::int32_t id, int k, float* d2s, std::int32_t* ids, int* count) {
  for (int j = 0; j < *count; ++j)
    if (ids[j] == id) return;
  int pos = *count;
  while (pos > 0 && (d2s[pos - 1] > d2 || (d2s[pos - 1] == d2 && ids[pos - 1] > id))) --pos;
  if (pos >= k) return;
  const int last = *count < k ? *count : k - 1;
  for (int j = last; j > pos; --j) {
    d2s[j] = d2s[j - 1];
    ids[j] = ids[j - 1];
  }
  d2s[pos] = d2;
  ids[pos] = id;
  if (*count < k) ++*count;
}

// Exact k nearest nodes of p within sqrt(max_d2), ascending; returns how many were found.
// `exclude` (a node id, or -1) is skipped (used for node-node edges).
NRSLAM_HD int KnnQuery(const NodeGridView& g, const Float3& p, int k, float max_d2, std::int32_t exclude,
                       std::int32_t* ids, float* d2s) {
  int count = 0;
  const int cx = CellCoord(p.x, g.inv_cell), cy = CellCoord(p.y, g.inv_cell), cz = CellCoord(p.z, g.inv_cell);
  const float reach = sqrtf(max_d2);
  const int max_ring = static_cast<int>(ceilf(reach * g.inv_cell));
  for (int ring = 0; ring <= max_ring; ++ring) {
    for (int dz = -ring; dz <= ring; ++dz)
      for (int dy = -ring; dy <= ring; ++dy) {
        // On the shell of this ring: all of the row when |dz| or |dy| is the ring, else its two ends.
        const bool full = dz == -ring || dz == ring || dy == -ring || dy == ring;
        const int step = full || ring == 0 ? 1 : 2 * ring;
        for (int dx = -ring; dx <= ring; dx += step) {
          const std::uint32_t b = HashCell(cx + dx, cy + dy, cz + dz, g.table_mask);
          for (std::int32_t s = g.bucket_start[b]; s < g.bucket_start[b + 1]; ++s) {
            const std::int32_t id = g.bucket_items[s];
            if (id == exclude) continue;
            const float d2 = Dist2(p, g.nodes[id]);
            if (d2 > max_d2) continue;
            if (count == k && (d2 > d2s[k - 1] || (d2 == d2s[k - 1] && id > ids[k - 1]))) continue;
            InsertSorted(d2, id, k, d2s, ids, &count);
          }
        }
      }
    // Every node not yet visited lies at least ring * cell away from p.
    const float bound = static_cast<float>(ring) * g.cell;
    if (count == k && d2s[k - 1] <= bound * bound) break;
    if (bound * bound > max_d2) break;
  }
  return count;
}

// Skinning weights of the `count` nearest nodes (ascending squared distances d2s; when
// count == k + 1 the last entry is only the (k+1)-th neighbour, used as a floor).
//  plain (continuous = false): w_j ∝ g_j = exp(-d_j^2 / 2 sigma^2), normalised, weights below
//    min_weight dropped (the nearest is always kept), renormalised — the seed's eq. 2.
//  continuous: w_j ∝ max(0, g_j - g_floor) with g_floor = max(g_{k+1}, g(support radius)), then
//    soft-thresholded by min_weight, so weights reach 0 exactly where a node leaves the k nearest
//    or the support radius: the warp is continuous in the point position (no cracks).
// Writes k slots: used ones (ids, w) first, unused ones (-1, 0).
NRSLAM_HD void SkinningWeights(int count, int k, const float* d2s, const std::int32_t* ids,
                               float inv_two_sigma2, float min_weight, bool continuous, float support_d2,
                               std::int32_t* out_ids, float* out_w) {
  float w[kMaxK + 1];
  const int n = count < k ? count : k;
  float floor_g = 0.f;
  if (continuous && count > 0) {
    // Relative to the nearest node, so that far points do not underflow to all-zero weights.
    const float g_support = expf(-(support_d2 - d2s[0]) * inv_two_sigma2);
    const float g_next = count > k ? expf(-(d2s[k] - d2s[0]) * inv_two_sigma2) : 0.f;
    floor_g = g_next > g_support ? g_next : g_support;
  }
  float sum = 0.f;
  for (int j = 0; j < n; ++j) {
    float g = expf(-(d2s[j] - d2s[0]) * inv_two_sigma2) - floor_g;
    w[j] = g > 0.f ? g : 0.f;
    sum += w[j];
  }
  if (n > 0 && !(sum > 0.f)) {  // degenerate tie with the floor: bind to the nearest node
    for (int j = 0; j < n; ++j) w[j] = j == 0 ? 1.f : 0.f;
    sum = 1.f;
  }
  float sum2 = 0.f;
  int used = 0;
  for (int j = 0; j < n; ++j) {
    float wn = w[j] / sum;
    if (continuous) {
      wn -= min_weight;
      if (wn <= 0.f) continue;
    } else if (wn < min_weight && j > 0) {
      continue;
    }
    w[used] = wn;
    out_ids[used] = ids[j];
    sum2 += wn;
    ++used;
  }
  if (used == 0 && n > 0) {  // soft threshold removed everything: keep the nearest
    w[0] = 1.f;
    out_ids[0] = ids[0];
    sum2 = 1.f;
    used = 1;
  }
  for (int j = 0; j < used; ++j) out_w[j] = w[j] / sum2;
  for (int j = used; j < k; ++j) {
    out_ids[j] = -1;
    out_w[j] = 0.f;
  }
}

NRSLAM_HD Float3 WarpByDisplacement(const Float3& p, const std::int32_t* ids, const float* w, int k,
                                    const Float3* disp) {
  float x = p.x, y = p.y, z = p.z;
  for (int j = 0; j < k; ++j) {
    const std::int32_t id = ids[j];
    if (id < 0) continue;
    const Float3 d = disp[id];
    x += w[j] * d.x;
    y += w[j] * d.y;
    z += w[j] * d.z;
  }
  return {x, y, z};
}

// Blends the nodes' dual quaternions (sign-aligned to the first used slot), normalises, and
// applies the result to p and to the normal n (rotation only, renormalised).
// Returns false (outputs = inputs) when the point has no node. n and out_n are both null (positions
// only) or both set.
NRSLAM_HD bool WarpByDualQuaternions(const Float3& p, const Float3* n, const std::int32_t* ids,
                                     const float* w, int k, const DualQuaternion* dq, Float3* out_p,
                                     Float3* out_n) {
  float r0 = 0, r1 = 0, r2 = 0, r3 = 0, d0 = 0, d1 = 0, d2 = 0, d3 = 0;
  int ref = -1;
  for (int j = 0; j < k; ++j) {
    const std::int32_t id = ids[j];
    if (id < 0) continue;
    const DualQuaternion& q = dq[id];
    float s = w[j];
    if (ref < 0) {
      ref = id;
    } else {
      const DualQuaternion& q0 = dq[ref];
      const float dot = q.real[0] * q0.real[0] + q.real[1] * q0.real[1] + q.real[2] * q0.real[2] +
                        q.real[3] * q0.real[3];
      if (dot < 0.f) s = -s;
    }
    r0 += s * q.real[0]; r1 += s * q.real[1]; r2 += s * q.real[2]; r3 += s * q.real[3];
    d0 += s * q.dual[0]; d1 += s * q.dual[1]; d2 += s * q.dual[2]; d3 += s * q.dual[3];
  }
  if (ref < 0) {
    *out_p = p;
    if (n != nullptr) *out_n = *n;
    return false;
  }
  const float inv = 1.f / sqrtf(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3);
  const float w_ = r0 * inv, x = r1 * inv, y = r2 * inv, z = r3 * inv;
  const float dw = d0 * inv, dx = d1 * inv, dy = d2 * inv, dz = d3 * inv;
  // t = 2 * vec(d * conj(r)) for unit r.
  const float tx = 2.f * (-dw * x + dx * w_ - dy * z + dz * y);
  const float ty = 2.f * (-dw * y + dy * w_ - dz * x + dx * z);
  const float tz = 2.f * (-dw * z + dz * w_ - dx * y + dy * x);
  // Rotation matrix of the unit quaternion (w_, x, y, z).
  const float xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz = x * z, yz = y * z;
  const float wx = w_ * x, wy = w_ * y, wz = w_ * z;
  const float R00 = 1.f - 2.f * (yy + zz), R01 = 2.f * (xy - wz), R02 = 2.f * (xz + wy);
  const float R10 = 2.f * (xy + wz), R11 = 1.f - 2.f * (xx + zz), R12 = 2.f * (yz - wx);
  const float R20 = 2.f * (xz - wy), R21 = 2.f * (yz + wx), R22 = 1.f - 2.f * (xx + yy);
  out_p->x = R00 * p.x + R01 * p.y + R02 * p.z + tx;
  out_p->y = R10 * p.x + R11 * p.y + R12 * p.z + ty;
  out_p->z = R20 * p.x + R21 * p.y + R22 * p.z + tz;
  if (n != nullptr) {
    float nx = R00 * n->x + R01 * n->y + R02 * n->z;
    float ny = R10 * n->x + R11 * n->y + R12 * n->z;
    float nz = R20 * n->x + R21 * n->y + R22 * n->z;
    const float len = sqrtf(nx * nx + ny * ny + nz * nz);
    if (len > 0.f) {
      nx /= len; ny /= len; nz /= len;
    }
    *out_n = {nx, ny, nz};
  }
  return true;
}

}  // namespace nrslam::kernels
