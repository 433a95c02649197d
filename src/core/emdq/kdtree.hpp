// Internal: a small static kd-tree over 2D or 3D double points for k-nearest-neighbour queries
// (build O(N log N), query O(log N + k) on average). Host only.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <numeric>
#include <utility>
#include <vector>

#include "emdq_kernels.hpp"

namespace nrslam::emdq_detail {

class KdTree {
 public:
  KdTree() = default;
  // `pts` must outlive the tree. dims = 2 ignores z.
  void Build(const kernels::emdq::V3* pts, std::size_t n, int dims) {
    pts_ = pts;
    dims_ = dims;
    idx_.resize(n);
    std::iota(idx_.begin(), idx_.end(), 0);
    nodes_.clear();
    nodes_.reserve(2 * n / kLeaf + 2);
    if (n > 0) BuildRec(0, static_cast<std::int32_t>(n));
    // Coordinates in tree order, so that leaf scans read contiguous memory.
    sorted_.resize(n);
    for (std::size_t k = 0; k < n; ++k) sorted_[k] = pts[idx_[k]];
    // Squared radius per expected neighbour from the bounding box (area in 2D, volume in 3D).
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    for (std::size_t k = 0; k < n; ++k) {
      const double c[3] = {pts[k].x, pts[k].y, pts[k].z};
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], c[a]);
        hi[a] = std::max(hi[a], c[a]);
      }
    }
    double ext[3];
    double maxext = 0;
    for (int a = 0; a < 3; ++a) maxext = std::max(maxext, n ? hi[a] - lo[a] : 0.0);
    for (int a = 0; a < 3; ++a) ext[a] = std::max(n ? hi[a] - lo[a] : 0.0, 1e-3 * maxext);
    if (maxext <= 0) {
      r2_guess_ = 1.0;
    } else if (dims == 2) {
      r2_guess_ = ext[0] * ext[1] / (3.14159265358979 * static_cast<double>(n));
    } else {
      const double v = ext[0] * ext[1] * ext[2] / (4.18879020478639 * static_cast<double>(n));
      r2_guess_ = std::cbrt(v) * std::cbrt(v);  // r^2 of one neighbour (times k: generous in 3D)
    }
  }

  std::size_t size() const { return idx_.size(); }

  // The k nearest points to q, nearest first (ties broken by index): ids and squared distances.
  // Returns the count (min(k, n)). Scratch vectors are reused by the caller.
  // `scratch` is per caller (queries may run concurrently). With sorted = false the order of the
  // result is unspecified (but deterministic).
  using Heap = std::vector<std::pair<double, std::int32_t>>;
  int Knn(const kernels::emdq::V3& q, int k, std::int32_t* ids, double* d2, Heap& cand, bool sorted = true) const {
    const int n = static_cast<int>(idx_.size());
    if (n == 0 || k <= 0) return 0;
    k = std::min(k, n);
    // Range search with a radius from the mean density, grown until it holds k points; then the k
    // smallest (d2, id) pairs, which is exactly the k-nearest set with ties broken by index.
    double r2 = 0.3 * r2_guess_ * k;  // a little under the even-spread radius; grown below
    for (int attempt = 0;; ++attempt) {
      cand.clear();
      Range(0, q, r2, cand);
      if (static_cast<int>(cand.size()) >= k || attempt > 60) break;
      r2 *= 1.8;
    }
    if (static_cast<int>(cand.size()) < k) {  // unreachable in practice: fall back to all points
      cand.clear();
      for (int t = 0; t < n; ++t) cand.emplace_back(Dist2Sorted(t, q), idx_[t]);
    }
    if (static_cast<int>(cand.size()) > k) std::nth_element(cand.begin(), cand.begin() + (k - 1), cand.end());
    if (sorted) std::sort(cand.begin(), cand.begin() + k);
    for (int t = 0; t < k; ++t) {
      d2[t] = cand[t].first;
      ids[t] = cand[t].second;
    }
    return k;
  }

  // The same k-nearest set for graph building, faster: candidates keyed by (float(d2) bits, id) in
  // one 64-bit integer (ties within float rounding broken by index), unordered result, exact double
  // d2 recomputed for the kept ones.
  int KnnUnordered(const kernels::emdq::V3& q, int k, std::int32_t* ids, double* d2, std::vector<std::uint64_t>& cand) const {
    const int n = static_cast<int>(idx_.size());
    if (n == 0 || k <= 0) return 0;
    k = std::min(k, n);
    double r2 = 0.3 * r2_guess_ * k;
    for (int attempt = 0;; ++attempt) {
      cand.clear();
      RangeKeys(0, q, r2, cand);
      if (static_cast<int>(cand.size()) >= k || attempt > 60) break;
      r2 *= 1.8;
    }
    if (static_cast<int>(cand.size()) < k) {
      cand.clear();
      for (int t = 0; t < n; ++t) cand.push_back(Key(Dist2Sorted(t, q), idx_[t]));
    }
    if (static_cast<int>(cand.size()) > k) std::nth_element(cand.begin(), cand.begin() + (k - 1), cand.end());
    for (int t = 0; t < k; ++t) {
      ids[t] = static_cast<std::int32_t>(cand[t] & 0xffffffffu);
      const auto& p = pts_[ids[t]];
      const double dx = p.x - q.x, dy = p.y - q.y, dz = dims_ == 3 ? p.z - q.z : 0.0;
      d2[t] = dx * dx + dy * dy + dz * dz;
    }
    return k;
  }

  // Points the tree reads (after the caller moved their storage, e.g. a std::vector move).
  void Rebind(const kernels::emdq::V3* pts) { pts_ = pts; }

 private:
  static constexpr int kLeaf = 16;
  struct Node {
    std::int32_t begin, end;  // range in idx_
    std::int32_t left = -1, right = -1;
    int axis = -1;            // -1 = leaf
    double split = 0;
  };

  double Coord(std::int32_t i, int a) const {
    const auto& p = pts_[i];
    return a == 0 ? p.x : (a == 1 ? p.y : p.z);
  }
  double Dist2(std::int32_t i, const kernels::emdq::V3& q) const {
    const auto& p = pts_[i];
    const double dx = p.x - q.x, dy = p.y - q.y, dz = dims_ == 3 ? p.z - q.z : 0.0;
    return dx * dx + dy * dy + dz * dz;
  }

  std::int32_t BuildRec(std::int32_t b, std::int32_t e) {
    const auto id = static_cast<std::int32_t>(nodes_.size());
    nodes_.push_back(Node{b, e});
    if (e - b <= kLeaf) return id;
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    for (std::int32_t k = b; k < e; ++k)
      for (int a = 0; a < dims_; ++a) {
        const double c = Coord(idx_[k], a);
        lo[a] = std::min(lo[a], c);
        hi[a] = std::max(hi[a], c);
      }
    int axis = 0;
    for (int a = 1; a < dims_; ++a)
      if (hi[a] - lo[a] > hi[axis] - lo[axis]) axis = a;
    if (hi[axis] - lo[axis] <= 0) return id;  // all identical: keep as a leaf
    const std::int32_t mid = b + (e - b) / 2;
    std::nth_element(idx_.begin() + b, idx_.begin() + mid, idx_.begin() + e, [&](std::int32_t i, std::int32_t j) {
      const double ci = Coord(i, axis), cj = Coord(j, axis);
      return ci < cj || (ci == cj && i < j);
    });
    const double split = Coord(idx_[mid], axis);
    const std::int32_t l = BuildRec(b, mid);
    const std::int32_t r = BuildRec(mid, e);
    nodes_[id].axis = axis;
    nodes_[id].split = split;
    nodes_[id].left = l;
    nodes_[id].right = r;
    return id;
  }

  double Dist2Sorted(std::int32_t t, const kernels::emdq::V3& q) const {
    const auto& p = sorted_[t];
    const double dx = p.x - q.x, dy = p.y - q.y, dz = dims_ == 3 ? p.z - q.z : 0.0;
    return dx * dx + dy * dy + dz * dz;
  }

  static std::uint64_t Key(double d2, std::int32_t id) {
    const float f = static_cast<float>(d2);
    std::uint32_t bits;
    std::memcpy(&bits, &f, sizeof(bits));
    return (static_cast<std::uint64_t>(bits) << 32) | static_cast<std::uint32_t>(id);
  }

  void RangeKeys(std::int32_t n, const kernels::emdq::V3& q, double r2, std::vector<std::uint64_t>& out) const {
    const Node& nd = nodes_[n];
    if (nd.axis < 0) {
      for (std::int32_t t = nd.begin; t < nd.end; ++t) {
        const double d = Dist2Sorted(t, q);
        if (d <= r2) out.push_back(Key(d, idx_[t]));
      }
      return;
    }
    const double qc = nd.axis == 0 ? q.x : (nd.axis == 1 ? q.y : q.z);
    const double diff = qc - nd.split;
    if (diff <= 0 || diff * diff <= r2) RangeKeys(nd.left, q, r2, out);
    if (diff >= 0 || diff * diff <= r2) RangeKeys(nd.right, q, r2, out);
  }

  void Range(std::int32_t n, const kernels::emdq::V3& q, double r2, Heap& out) const {
    const Node& nd = nodes_[n];
    if (nd.axis < 0) {
      for (std::int32_t t = nd.begin; t < nd.end; ++t) {
        const double d = Dist2Sorted(t, q);
        if (d <= r2) out.emplace_back(d, idx_[t]);
      }
      return;
    }
    const double qc = nd.axis == 0 ? q.x : (nd.axis == 1 ? q.y : q.z);
    const double diff = qc - nd.split;
    // Points equal to the split may lie on either side: visit a side unless it is strictly out of reach.
    if (diff <= 0 || diff * diff <= r2) Range(nd.left, q, r2, out);
    if (diff >= 0 || diff * diff <= r2) Range(nd.right, q, r2, out);
  }

  const kernels::emdq::V3* pts_ = nullptr;
  int dims_ = 3;
  std::vector<std::int32_t> idx_;
  std::vector<Node> nodes_;
  std::vector<kernels::emdq::V3> sorted_;
  double r2_guess_ = 1.0;
};

}  // namespace nrslam::emdq_detail
