// The EMDQ kd-tree and bucket-grid k-nearest queries against brute force (2D and 3D, uniform, clustered and
// duplicated points, k from 1 to N).
#include <algorithm>
#include <catch2/catch.hpp>
#include <random>
#include <set>
#include <vector>

#include "../../src/core/emdq/grid_knn.hpp"
#include "../../src/core/emdq/kdtree.hpp"

namespace ke = nrslam::kernels::emdq;

namespace {

std::vector<ke::V3> MakePoints(int n, int dims, int kind, std::mt19937& rng) {
  std::uniform_real_distribution<double> u(-1, 1);
  std::vector<ke::V3> p(n);
  for (int i = 0; i < n; ++i) {
    p[i] = {u(rng), u(rng), dims == 3 ? u(rng) : 0.0};
    if (kind == 1) p[i] = {0.01 * p[i].x + (i % 3), 0.01 * p[i].y, 0.01 * p[i].z};  // three tight clusters
    if (kind == 2 && i % 4 != 0) p[i] = p[i - i % 4];                                 // exact duplicates
  }
  return p;
}

// The k smallest (d2, id) pairs by brute force: the reference set (ties broken by index).
std::vector<std::pair<double, int>> Brute(const std::vector<ke::V3>& p, const ke::V3& q, int k, int dims) {
  std::vector<std::pair<double, int>> all;
  for (int i = 0; i < static_cast<int>(p.size()); ++i) {
    const double dx = p[i].x - q.x, dy = p[i].y - q.y, dz = dims == 3 ? p[i].z - q.z : 0.0;
    all.emplace_back(dx * dx + dy * dy + dz * dz, i);
  }
  std::sort(all.begin(), all.end());
  all.resize(std::min<std::size_t>(k, all.size()));
  return all;
}

}  // namespace

TEST_CASE("emdq kd-tree and grid k-nearest queries match brute force", "[emdq]") {
  std::mt19937 rng(7);
  for (int dims : {2, 3})
    for (int kind : {0, 1, 2})
      for (int n : {1, 17, 300}) {
        const auto pts = MakePoints(n, dims, kind, rng);
        nrslam::emdq_detail::KdTree tree;
        tree.Build(pts.data(), pts.size(), dims);
        nrslam::emdq_detail::GridKnn grid;
        grid.Build(pts.data(), pts.size(), dims, 51);
        std::vector<std::uint64_t> keys;
        nrslam::emdq_detail::KdTree::Heap heap;
        for (int k : {1, 5, 51, n}) {
          std::vector<std::int32_t> ids(k);
          std::vector<double> d2(k);
          for (int qi = 0; qi < std::min(n, 40) + 5; ++qi) {
            // Data points, then a few queries off the data (some outside the bounding box).
            const ke::V3 q = qi < std::min(n, 40) ? pts[qi] : ke::V3{0.9 * qi - 40.0, 0.37, dims == 3 ? -0.5 : 0.0};
            const auto ref = Brute(pts, q, k, dims);
            const int kk = static_cast<int>(ref.size());
            // Unordered (graph) queries, kd-tree and grid: same distances as a multiset; the same
            // ids except among ties; the grid returns exactly the kd-tree's set.
            const int c = tree.KnnUnordered(q, k, ids.data(), d2.data(), keys);
            std::vector<std::int32_t> gids(k);
            std::vector<double> gd2(k);
            const int cg = grid.KnnUnordered(q, k, gids.data(), gd2.data(), keys);
            REQUIRE(cg == c);
            CHECK(std::set<int>(gids.begin(), gids.begin() + cg) == std::set<int>(ids.begin(), ids.begin() + c));
            REQUIRE(c == kk);
            std::multiset<double> got_d(d2.begin(), d2.begin() + c), ref_d;
            for (const auto& r : ref) ref_d.insert(r.first);
            CHECK(got_d == ref_d);
            std::set<int> uniq(ids.begin(), ids.begin() + c);
            CHECK(static_cast<int>(uniq.size()) == c);
            if (kind == 0) {  // no ties: identical sets
              std::set<int> ref_ids;
              for (const auto& r : ref) ref_ids.insert(r.second);
              CHECK(uniq == ref_ids);
            }
            // Sorted (field) query: exactly the reference, in order.
            const int cs = tree.Knn(q, k, ids.data(), d2.data(), heap);
            REQUIRE(cs == kk);
            for (int t = 0; t < cs; ++t) {
              CHECK(ids[t] == ref[t].second);
              CHECK(d2[t] == ref[t].first);
            }
          }
        }
      }
}
