// nrslam: the deformation-node graph (embedded deformation with Gaussian skinning weights).
//
// Nodes are sampled from a point cloud with a node spacing r (voxel grid or Poisson disk). Each
// point p is bound to its k nearest nodes within a support radius with normalised Gaussian weights
//   w_i^p ∝ exp(-||x_i0 - x_p0||^2 / (2 sigma^2)),   sum_i w_i^p = 1,
// small weights dropped (seed 000 eq. 2; PIPELINES.md step 5). Nodes are joined by edges to their
// nearest neighbours within an edge radius, weighted exp(-d^2 / (2 sigma^2)).
//
// Warps: a point moves by the weighted sum of its nodes' displacements, or — with per-node rigid
// transforms — points and normals move by dual-quaternion linear blending (Kavan et al.) with sign
// alignment to the nearest node's rotation.
//
// The graph lives on the backend of the Context it was built with: on CUDA its spatial index and
// node positions are kept in device memory, skinning weights are computed there, and warps read
// and write device Buffers. Host copies happen only on request.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <span>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/eigen_conversions.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

enum class NodeSampling {
  kVoxelGrid,    // one node per occupied voxel of size node_spacing: the point nearest the voxel's centroid
  kPoissonDisk,  // greedy Poisson-disk: no two nodes closer than node_spacing (seeded visiting order)
};
NRSLAM_EXPORT std::string_view ToString(NodeSampling s);

// Largest supported nodes_per_point (kernels keep the k nearest in registers).
inline constexpr int kMaxNodesPerPoint = 16;

struct NRSLAM_EXPORT DeformationGraphOptions {
  // Node spacing r, metres. > 0.
  double node_spacing = 0.005;
  NodeSampling sampling = NodeSampling::kVoxelGrid;
  // k: nodes bound to each point. 1 <= k <= kMaxNodesPerPoint, and <= the number of nodes.
  int nodes_per_point = 8;
  // Gaussian sigma of the skinning and edge weights, metres; 0 = node_spacing (alpha = 1/(2 r^2)).
  double weight_sigma = 0.0;
  // Nodes farther than this from a point get no weight, metres; 0 = 3 * node_spacing.
  double support_radius = 0.0;
  // A point is covered when a node lies within this distance, metres; 0 = 2 * node_spacing.
  // Build() guarantees every input point is covered; AddNodesForUncoveredPoints() restores it.
  double coverage_radius = 0.0;
  // Normalised weights below this are dropped and the rest renormalised. In [0, 1).
  double min_weight = 1e-3;
  // true: w_i ∝ max(0, g_i - g_floor), g_floor the Gaussian of the (k+1)-th node or of the support
  // radius, and min_weight applied as a soft threshold: weights fade to 0 where a node leaves the
  // k nearest, so warps are continuous (no cracks between points bound to different nodes).
  // false: the plain normalised Gaussian of the seed's eq. 2 with small weights cut.
  bool continuous_weights = true;
  // Node-node edges: each node links to up to this many nearest nodes within edge_radius. >= 1.
  int edges_per_node = 8;
  // Metres; 0 = 2.5 * node_spacing.
  double edge_radius = 0.0;
  // Seed of the Poisson-disk visiting order (results are deterministic for a seed).
  std::uint64_t seed = 0;

  // Names the first bad field, e.g. "DeformationGraphOptions.node_spacing = -1: must be > 0".
  Status Validate() const;

  double sigma() const { return weight_sigma > 0 ? weight_sigma : node_spacing; }
  double support() const { return support_radius > 0 ? support_radius : 3.0 * node_spacing; }
  double coverage() const { return coverage_radius > 0 ? coverage_radius : 2.0 * node_spacing; }
  double edge_reach() const { return edge_radius > 0 ? edge_radius : 2.5 * node_spacing; }
};

struct GraphEdge {
  std::int32_t a = 0, b = 0;  // node indices, a < b
  float weight = 0;           // exp(-|x_a - x_b|^2 / (2 sigma^2))
};

// Per-point binding to nodes, stored in the memory of the graph's backend.
struct Skinning {
  int k = 0;                       // slots per point
  std::size_t num_points = 0;
  std::size_t num_nodes = 0;       // nodes of the graph when the skinning was computed
  Buffer<std::int32_t> node_index; // num_points * k; slot order: nearest node first; -1 = unused
  Buffer<float> weight;            // num_points * k; used slots sum to 1; all 0 for uncovered points
  std::size_t num_unbound = 0;     // points with no node inside the support radius (they do not move)
  std::uint64_t graph_id = 0;      // DeformationGraph::id() of the graph it was computed for
};

class NRSLAM_EXPORT DeformationGraph {
 public:
  DeformationGraph();
  ~DeformationGraph();
  DeformationGraph(DeformationGraph&&) noexcept;
  DeformationGraph& operator=(DeformationGraph&&) noexcept;
  DeformationGraph(const DeformationGraph&) = delete;
  DeformationGraph& operator=(const DeformationGraph&) = delete;

  // Samples nodes from `points` (metres) and links them. Errors: invalid options, empty cloud,
  // non-finite coordinates (the index is named), fewer nodes than nodes_per_point.
  static Expected<DeformationGraph> Build(const Context& ctx, std::span<const Eigen::Vector3f> points,
                                          const DeformationGraphOptions& options = {});

  // Adds nodes (Poisson disk at node_spacing over the uncovered points) so that every point in
  // `points` has a node within coverage_radius; relinks the edges. Returns the number added.
  Expected<int> AddNodesForUncoveredPoints(std::span<const Eigen::Vector3f> points);

  // k nearest nodes and normalised weights for each point. `points` must be in the graph's backend
  // memory. Non-finite coordinates are an error naming the first bad index.
  Expected<Skinning> ComputeSkinning(const Buffer<Float3>& points) const;
  // Same, for host points (uploaded to the backend first).
  Expected<Skinning> ComputeSkinning(std::span<const Eigen::Vector3f> points) const;
  // Same result in host arrays (points.size() * k ids and weights), computed on the host with the
  // context's CPU threads whatever the backend: for host-side loops over a few thousand points,
  // where a device round trip (allocation, upload, download) costs more than the work. The kernel
  // is the CPU backend's, so on a CUDA context the ids and weights are the CPU backend's.
  Status ComputeSkinningOnHost(std::span<const Eigen::Vector3f> points, std::vector<std::int32_t>* node_index,
                               std::vector<float>* weight, std::size_t* num_unbound = nullptr) const;
  // The inverse of the displacement warp, on the host like ComputeSkinningOnHost: for each world
  // point y the canonical point x with x + sum_k w_k(x) d_k = y, by `iterations` fixed-point steps
  // x <- y - sum_k w_k(x) d_k from x = y (weights of the skinning at the current x, the sum in
  // double precision), then the skinning of the final x into node_index / weight (k per point).
  // One parallel pass over the points (each point's steps are independent): the same result as
  // `iterations` + 1 calls of ComputeSkinningOnHost with the updates in between. `displacements`
  // has one entry per node. Errors: wrong displacement count, a non-finite displacement (node
  // named), iterations < 0, non-finite points (the first bad index named).
  Status InverseWarpOnHost(std::span<const Eigen::Vector3f> world, std::span<const Float3> displacements,
                           int iterations, std::vector<Eigen::Vector3f>* canonical,
                           std::vector<std::int32_t>* node_index, std::vector<float>* weight) const;
  // Brings `skinning` of `points` (the same points it was computed for) up to date after nodes
  // were added: only points within the support radius of a new node are recomputed, in place, so
  // the result equals ComputeSkinning(points) at a fraction of the cost. A skinning of another graph
  // (other id()) or another k is recomputed in full. Returns how many points were recomputed.
  Expected<std::size_t> UpdateSkinning(const Buffer<Float3>& points, Skinning& skinning) const;

  // Identifies this graph's node set: set by Build(), unchanged by AddNodesForUncoveredPoints()
  // (which only appends nodes), so a skinning stays valid for its first num_nodes nodes.
  std::uint64_t id() const;

  const Context& context() const;
  const DeformationGraphOptions& options() const;
  int num_nodes() const;
  // Canonical node positions (host copy, always current).
  const std::vector<Eigen::Vector3f>& nodes() const;
  // Node positions in the backend's memory.
  const Buffer<Float3>& device_nodes() const;
  const std::vector<GraphEdge>& edges() const;

  class Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

// x'_p = x_p + sum_i w_i^p d_i. All buffers must belong to the skinning's backend; `out` is resized.
// `out` may not alias `points`.
NRSLAM_EXPORT Status WarpPoints(const Skinning& skinning, const Buffer<Float3>& points,
                                const Buffer<Float3>& node_displacements, Buffer<Float3>& out);

// Dual-quaternion blending of per-node rigid transforms (each maps canonical to deformed space):
// x'_p = DLB_p(x_p), n'_p = R(DLB_p) n_p (unit). `normals` may be empty (then out_normals is too).
NRSLAM_EXPORT Status WarpPointsAndNormals(const Skinning& skinning, const Buffer<Float3>& points,
                                          const Buffer<Float3>& normals,
                                          const Buffer<DualQuaternion>& node_transforms,
                                          Buffer<Float3>& out_points, Buffer<Float3>& out_normals);

// Host <-> backend helpers for Eigen point arrays.
NRSLAM_EXPORT Expected<Buffer<Float3>> UploadPoints(const Context& ctx, std::span<const Eigen::Vector3f> points);
NRSLAM_EXPORT Expected<std::vector<Eigen::Vector3f>> DownloadPoints(const Buffer<Float3>& points);

}  // namespace nrslam
