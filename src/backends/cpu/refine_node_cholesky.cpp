#include "backends/cpu/refine_node_cholesky.hpp"

#include <Eigen/Core>
#include <Eigen/SparseCholesky>
#include <Eigen/SparseCore>
#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

namespace nrslam::backends::cpu {
namespace {

class EigenNodeCholesky final : public NodeCholesky {
 public:
  bool Analyze(const slam::RefineProblem& p) override {
    p_ = &p;
    const int n = p.num_nodes;
    // Lower-triangle entries (row >= col), one per (match, slot pair), ARAP edge and diagonal; the
    // value slot of each is found after sorting and merging duplicates.
    std::vector<std::pair<std::int64_t, std::int32_t>> keys;  // (col * n + row, source index)
    keys.reserve(p.matches.size() * 12 + p.arap.size() + static_cast<std::size_t>(n));
    auto key = [n](int a, int b) {
      const int r = std::max(a, b), c = std::min(a, b);
      return static_cast<std::int64_t>(c) * n + r;
    };
    match_pairs_.clear();
    pair_start_.assign(p.matches.size() + 1, 0);
    for (std::size_t m = 0; m < p.matches.size(); ++m) {
      const slam::MatchEdge& e = p.matches[m];
      for (int s = 0; s < slam::kMaxEdgeNodes; ++s) {
        if (e.node[s] < 0) continue;
        for (int u = s + 1; u < slam::kMaxEdgeNodes; ++u) {
          if (e.node[u] < 0) continue;
          // A node named twice (not rejected by ValidateRefine) gets 2 w_s w_u on its diagonal.
          for (int twice = 0; twice < (e.node[s] == e.node[u] ? 2 : 1); ++twice) {
            keys.push_back({key(e.node[s], e.node[u]), static_cast<std::int32_t>(match_pairs_.size())});
            match_pairs_.push_back({static_cast<std::int8_t>(s), static_cast<std::int8_t>(u)});
          }
        }
      }
      pair_start_[m + 1] = static_cast<std::int32_t>(match_pairs_.size());
    }
    const auto np = static_cast<std::int32_t>(match_pairs_.size());
    const auto na = static_cast<std::int32_t>(p.arap.size());
    for (std::int32_t a = 0; a < na; ++a) keys.push_back({key(p.arap[a].a, p.arap[a].b), np + a});
    for (int i = 0; i < n; ++i) keys.push_back({key(i, i), np + na + i});
    std::sort(keys.begin(), keys.end());
    slot_.assign(keys.size(), 0);
    std::vector<int> outer(static_cast<std::size_t>(n) + 1, 0);
    std::vector<int> inner;
    inner.reserve(keys.size());
    std::int64_t last = -1;
    for (const auto& [k, src] : keys) {
      if (k != last) {
        inner.push_back(static_cast<int>(k % n));
        ++outer[static_cast<std::size_t>(k / n) + 1];
        last = k;
      }
      slot_[static_cast<std::size_t>(src)] = static_cast<std::int32_t>(inner.size() - 1);
    }
    for (int c = 0; c < n; ++c) outer[c + 1] += outer[c];
    K_.resize(n, n);
    K_.resizeNonZeros(static_cast<Eigen::Index>(inner.size()));
    std::copy(outer.begin(), outer.end(), K_.outerIndexPtr());
    std::copy(inner.begin(), inner.end(), K_.innerIndexPtr());
    std::fill(K_.valuePtr(), K_.valuePtr() + inner.size(), 0.0);
    llt_.analyzePattern(K_);
    return llt_.info() == Eigen::Success;
  }

  bool Factor(const double* W, const double* kdiag) override {
    const slam::RefineProblem& p = *p_;
    double* v = K_.valuePtr();
    std::fill(v, v + K_.nonZeros(), 0.0);
    const auto np = static_cast<std::size_t>(match_pairs_.size());
    for (std::size_t m = 0; m < p.matches.size(); ++m) {
      const slam::MatchEdge& e = p.matches[m];
      for (std::int32_t q = pair_start_[m]; q < pair_start_[m + 1]; ++q) {
        const auto [s, u] = match_pairs_[static_cast<std::size_t>(q)];
        v[slot_[static_cast<std::size_t>(q)]] += W[m] * static_cast<double>(e.w[s]) * e.w[u];
      }
    }
    for (std::size_t a = 0; a < p.arap.size(); ++a)
      v[slot_[np + a]] -= p.lambda * static_cast<double>(p.arap[a].weight);
    const auto n = static_cast<std::size_t>(p.num_nodes);
    for (std::size_t i = 0; i < n; ++i) v[slot_[np + p.arap.size() + i]] += kdiag[i];
    llt_.factorize(K_);
    return llt_.info() == Eigen::Success;
  }

  void Solve(double* B, int ncols) override {
    Eigen::Map<Eigen::MatrixXd> X(B, K_.rows(), ncols);
    X = llt_.solve(X);
  }

 private:
  const slam::RefineProblem* p_ = nullptr;
  std::vector<std::pair<std::int8_t, std::int8_t>> match_pairs_;  // slot pairs of each match's node pairs
  std::vector<std::int32_t> pair_start_;  // per match, into match_pairs_
  std::vector<std::int32_t> slot_;        // value index of every pair, ARAP edge and diagonal entry
  Eigen::SparseMatrix<double> K_;         // lower triangle, column-major
  Eigen::SimplicialLLT<Eigen::SparseMatrix<double>, Eigen::Lower, Eigen::AMDOrdering<int>> llt_;
};

}  // namespace

std::unique_ptr<NodeCholesky> MakeNodeCholesky() { return std::make_unique<EigenNodeCholesky>(); }

}  // namespace nrslam::backends::cpu
