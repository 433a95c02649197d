// Internal: node-side adjacency of a refinement problem (header-only, no CUDA or TBB), shared by
// the CPU and CUDA backends of the Gauss-Newton / PCG solver.
#pragma once

#include <cstdint>
#include <vector>

#include "slam/refine_problem.hpp"

namespace nrslam::backends {

// Node-side adjacency in CSR form, so that J^T products gather per node (no atomics, the same
// summation order on every run and on both backends).
struct RefineLayout {
  int num_nodes = 0;
  std::vector<std::int32_t> match_start;  // num_nodes + 1
  std::vector<std::int32_t> match_index;  // match of each (node, match) pair
  std::vector<float> match_w;             // its skinning weight w_mk
  std::vector<std::int32_t> arap_start;   // num_nodes + 1
  std::vector<std::int32_t> arap_other;   // the other node of each incident ARAP edge
  std::vector<float> arap_w;              // its weight w_e (times lambda in the energy)
};

// Builds the layout of a validated problem (slam::ValidateRefine).
inline RefineLayout BuildRefineLayout(const slam::RefineProblem& p) {
  RefineLayout l;
  const int n = p.num_nodes;
  l.num_nodes = n;
  l.match_start.assign(static_cast<std::size_t>(n) + 1, 0);
  l.arap_start.assign(static_cast<std::size_t>(n) + 1, 0);
  for (const slam::MatchEdge& m : p.matches)
    for (int k = 0; k < slam::kMaxEdgeNodes; ++k)
      if (m.node[k] >= 0) ++l.match_start[static_cast<std::size_t>(m.node[k]) + 1];
  for (const slam::ArapEdge& e : p.arap) {
    ++l.arap_start[static_cast<std::size_t>(e.a) + 1];
    ++l.arap_start[static_cast<std::size_t>(e.b) + 1];
  }
  for (int i = 0; i < n; ++i) {
    l.match_start[i + 1] += l.match_start[i];
    l.arap_start[i + 1] += l.arap_start[i];
  }
  l.match_index.resize(static_cast<std::size_t>(l.match_start[n]));
  l.match_w.resize(l.match_index.size());
  l.arap_other.resize(static_cast<std::size_t>(l.arap_start[n]));
  l.arap_w.resize(l.arap_other.size());
  std::vector<std::int32_t> fill(l.match_start.begin(), l.match_start.end() - 1);
  for (std::size_t mi = 0; mi < p.matches.size(); ++mi) {
    const slam::MatchEdge& m = p.matches[mi];
    for (int k = 0; k < slam::kMaxEdgeNodes; ++k) {
      if (m.node[k] < 0) continue;
      const std::int32_t at = fill[static_cast<std::size_t>(m.node[k])]++;
      l.match_index[static_cast<std::size_t>(at)] = static_cast<std::int32_t>(mi);
      l.match_w[static_cast<std::size_t>(at)] = m.w[k];
    }
  }
  fill.assign(l.arap_start.begin(), l.arap_start.end() - 1);
  for (const slam::ArapEdge& e : p.arap) {
    std::int32_t at = fill[static_cast<std::size_t>(e.a)]++;
    l.arap_other[static_cast<std::size_t>(at)] = e.b;
    l.arap_w[static_cast<std::size_t>(at)] = e.weight;
    at = fill[static_cast<std::size_t>(e.b)]++;
    l.arap_other[static_cast<std::size_t>(at)] = e.a;
    l.arap_w[static_cast<std::size_t>(at)] = e.weight;
  }
  return l;
}


}  // namespace nrslam::backends
