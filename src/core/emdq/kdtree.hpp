// Internal: a small static kd-tree over 2D or 3D double points for k-nearest-neighbour queries
// (build O(N log N), query O(log N + k) on average). Host only.
#pragma once

#include <algorithm>
#include <cstdint>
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
  }

  std::size_t size() const { return idx_.size(); }

  // The k nearest points to q, nearest first (ties broken by index): ids and squared distances.
  // Returns the count (min(k, n)). Scratch vectors are reused by the caller.
  // `scratch` is per caller (queries may run concurrently).
  using Heap = std::vector<std::pair<double, std::int32_t>>;
  int Knn(const kernels::emdq::V3& q, int k, std::int32_t* ids, double* d2, Heap& heap_) const {
    if (idx_.empty() || k <= 0) return 0;
    heap_.clear();
    Search(0, q, k, heap_);
    std::sort_heap(heap_.begin(), heap_.end());
    const int count = static_cast<int>(heap_.size());
    for (int t = 0; t < count; ++t) {
      d2[t] = heap_[t].first;
      ids[t] = heap_[t].second;
    }
    return count;
  }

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

  // Max-heap of (d2, id) of the best k so far (lexicographic order breaks ties by index).
  static void Insert(std::int32_t i, double d, int k, Heap& heap_) {
    const std::pair<double, std::int32_t> e(d, i);
    if (static_cast<int>(heap_.size()) < k) {
      heap_.push_back(e);
      std::push_heap(heap_.begin(), heap_.end());
    } else if (e < heap_.front()) {
      std::pop_heap(heap_.begin(), heap_.end());
      heap_.back() = e;
      std::push_heap(heap_.begin(), heap_.end());
    }
  }

  void Search(std::int32_t n, const kernels::emdq::V3& q, int k, Heap& heap_) const {
    const Node& nd = nodes_[n];
    if (nd.axis < 0) {
      for (std::int32_t t = nd.begin; t < nd.end; ++t) {
        const auto& p = sorted_[t];
        const double dx = p.x - q.x, dy = p.y - q.y, dz = dims_ == 3 ? p.z - q.z : 0.0;
        const double d = dx * dx + dy * dy + dz * dz;
        if (static_cast<int>(heap_.size()) < k || d <= heap_.front().first) Insert(idx_[t], d, k, heap_);
      }
      return;
    }
    const double qc = nd.axis == 0 ? q.x : (nd.axis == 1 ? q.y : q.z);
    const double diff = qc - nd.split;
    const std::int32_t first = diff < 0 ? nd.left : nd.right;
    const std::int32_t second = diff < 0 ? nd.right : nd.left;
    Search(first, q, k, heap_);
    // <= so that equal-distance points across the plane are still visited (deterministic ties).
    if (static_cast<int>(heap_.size()) < k || diff * diff <= heap_.front().first) Search(second, q, k, heap_);
  }

  const kernels::emdq::V3* pts_ = nullptr;
  int dims_ = 3;
  std::vector<std::int32_t> idx_;
  std::vector<Node> nodes_;
  std::vector<kernels::emdq::V3> sorted_;
};

}  // namespace nrslam::emdq_detail
