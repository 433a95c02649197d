#include "nrslam/deformation/deformation_graph.hpp"

#include <tbb/parallel_for.h>
#include <tbb/parallel_sort.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <numeric>
#include <random>
#include <unordered_map>

#include "backends/backend_ops.hpp"
#include "context_impl.hpp"
#include "validate.hpp"

namespace nrslam {

std::string_view ToString(NodeSampling s) {
  switch (s) {
    case NodeSampling::kVoxelGrid: return "voxel_grid";
    case NodeSampling::kPoissonDisk: return "poisson_disk";
  }
  return "unknown";
}

Status DeformationGraphOptions::Validate() const {
  constexpr const char* kOwner = "DeformationGraphOptions";
  NRSLAM_OPTION_FINITE(kOwner, node_spacing);
  NRSLAM_OPTION_GT(kOwner, node_spacing, 0);
  NRSLAM_OPTION_GE(kOwner, nodes_per_point, 1);
  NRSLAM_OPTION_LE(kOwner, nodes_per_point, kMaxNodesPerPoint);
  NRSLAM_OPTION_FINITE(kOwner, weight_sigma);
  NRSLAM_OPTION_GE(kOwner, weight_sigma, 0);
  NRSLAM_OPTION_FINITE(kOwner, support_radius);
  NRSLAM_OPTION_GE(kOwner, support_radius, 0);
  NRSLAM_OPTION_FINITE(kOwner, coverage_radius);
  NRSLAM_OPTION_GE(kOwner, coverage_radius, 0);
  NRSLAM_OPTION_GE(kOwner, min_weight, 0);
  NRSLAM_OPTION_LT(kOwner, min_weight, 1);
  NRSLAM_OPTION_GE(kOwner, edges_per_node, 1);
  NRSLAM_OPTION_LE(kOwner, edges_per_node, kMaxNodesPerPoint);
  NRSLAM_OPTION_FINITE(kOwner, edge_radius);
  NRSLAM_OPTION_GE(kOwner, edge_radius, 0);
  if (coverage() > support())
    return InvalidArgument("DeformationGraphOptions: coverage radius " + std::to_string(coverage()) +
                           " exceeds the support radius " + std::to_string(support()) +
                           " (a covered point could get no weight)");
  return Status::Ok();
}

// ---- implementation ----------------------------------------------------------------------------

class DeformationGraph::Impl {
 public:
  Context ctx;
  DeformationGraphOptions options;
  std::uint64_t id = 0;  // see DeformationGraph::id()
  std::vector<Eigen::Vector3f> nodes;
  std::vector<GraphEdge> edges;
  // Host spatial hash over the nodes (always kept, for host-side queries).
  std::vector<std::int32_t> bucket_start, bucket_items;
  std::uint32_t table_mask = 0;
  float cell = 0;
  // The same in the backend's memory.
  Buffer<Float3> dev_nodes;
  Buffer<std::int32_t> dev_start, dev_items;

  kernels::NodeGridView HostView() const {
    kernels::NodeGridView v;
    v.nodes = reinterpret_cast<const Float3*>(nodes.data());
    v.bucket_start = bucket_start.data();
    v.bucket_items = bucket_items.data();
    v.table_mask = table_mask;
    v.cell = cell;
    v.inv_cell = 1.f / cell;
    return v;
  }
  kernels::NodeGridView BackendView() const {
    kernels::NodeGridView v = HostView();
    v.nodes = dev_nodes.data();
    v.bucket_start = dev_start.data();
    v.bucket_items = dev_items.data();
    return v;
  }

  Status Rebuild();  // grid + edges + backend copies after the node set changed
  // The skinning kernel's arguments for `n` points on `grid` (host or backend view) into ids / w.
  backends::SkinningArgs SkinArgs(const kernels::NodeGridView& grid, const Float3* pts, std::size_t n, int k,
                                  std::int32_t* ids, float* w) const;
  // Runs the skinning kernel of the backend into s (k, buffers set), optionally filtered.
  Status RunSkinning(const Buffer<Float3>& points, Skinning& s, const kernels::CellFilterView& filter,
                     backends::SkinningResult* r) const;
};

static_assert(sizeof(Eigen::Vector3f) == sizeof(Float3), "Eigen::Vector3f must be 3 packed floats");

namespace {

std::int64_t CellKey(int ix, int iy, int iz) {
  constexpr std::int64_t kOff = 1 << 20;
  return ((static_cast<std::int64_t>(ix) + kOff) << 42) | ((static_cast<std::int64_t>(iy) + kOff) << 21) |
         (static_cast<std::int64_t>(iz) + kOff);
}

Status CheckPoints(std::span<const Eigen::Vector3f> points, const char* what) {
  if (points.empty()) return InvalidArgument(std::string(what) + ": the point cloud is empty");
  for (std::size_t i = 0; i < points.size(); ++i)
    if (!points[i].allFinite())
      return InvalidArgument(std::string(what) + ": point " + std::to_string(i) + " has non-finite coordinates");
  // The cell key packs 21 bits per axis.
  return Status::Ok();
}

Status CheckExtent(std::span<const Eigen::Vector3f> points, double spacing, const char* what) {
  const double limit = static_cast<double>(1 << 19) * spacing;
  for (std::size_t i = 0; i < points.size(); ++i)
    if (points[i].cwiseAbs().maxCoeff() > limit)
      return InvalidArgument(std::string(what) + ": point " + std::to_string(i) + " lies farther than " +
                             std::to_string(limit) + " m from the origin for a node spacing of " +
                             std::to_string(spacing) + " m");
  return Status::Ok();
}

std::vector<Eigen::Vector3f> SampleVoxelGrid(const Context& ctx, std::span<const Eigen::Vector3f> points,
                                             double spacing) {
  const std::size_t n = points.size();
  const float inv = static_cast<float>(1.0 / spacing);
  std::vector<std::pair<std::int64_t, std::int32_t>> keyed(n);
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, 4096), [&](const auto& r) {
      for (std::size_t i = r.begin(); i < r.end(); ++i) {
        const auto& p = points[i];
        keyed[i] = {CellKey(static_cast<int>(std::floor(p.x() * inv)), static_cast<int>(std::floor(p.y() * inv)),
                            static_cast<int>(std::floor(p.z() * inv))),
                    static_cast<std::int32_t>(i)};
      }
    });
    tbb::parallel_sort(keyed.begin(), keyed.end());
  });
  std::vector<std::size_t> starts;
  for (std::size_t i = 0; i < n; ++i)
    if (i == 0 || keyed[i].first != keyed[i - 1].first) starts.push_back(i);
  starts.push_back(n);
  std::vector<Eigen::Vector3f> nodes(starts.size() - 1);
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, nodes.size(), 256), [&](const auto& r) {
      for (std::size_t g = r.begin(); g < r.end(); ++g) {
        Eigen::Vector3d c = Eigen::Vector3d::Zero();
        for (std::size_t j = starts[g]; j < starts[g + 1]; ++j) c += points[keyed[j].second].cast<double>();
        c /= static_cast<double>(starts[g + 1] - starts[g]);
        double best = 1e300;
        std::int32_t best_i = keyed[starts[g]].second;
        for (std::size_t j = starts[g]; j < starts[g + 1]; ++j) {
          const double d = (points[keyed[j].second].cast<double>() - c).squaredNorm();
          if (d < best) {
            best = d;
            best_i = keyed[j].second;
          }
        }
        nodes[g] = points[best_i];
      }
    });
  });
  return nodes;
}

// Greedy Poisson-disk sampling: visits `candidates` in a seeded random order and keeps a point
// when no kept node (including `existing`) lies within `radius`.
std::vector<Eigen::Vector3f> SamplePoissonDisk(std::span<const Eigen::Vector3f> points,
                                               const std::vector<std::int32_t>& candidates,
                                               const std::vector<Eigen::Vector3f>& existing, double radius,
                                               std::uint64_t seed) {
  const float inv = static_cast<float>(1.0 / radius);
  const float r2 = static_cast<float>(radius * radius);
  std::unordered_map<std::int64_t, std::vector<std::int32_t>> grid;
  grid.reserve(candidates.size() / 4 + existing.size() + 16);
  std::vector<Eigen::Vector3f> kept = existing;
  auto cell_of = [&](const Eigen::Vector3f& p) {
    return Eigen::Vector3i(static_cast<int>(std::floor(p.x() * inv)), static_cast<int>(std::floor(p.y() * inv)),
                           static_cast<int>(std::floor(p.z() * inv)));
  };
  for (std::size_t i = 0; i < kept.size(); ++i) {
    const Eigen::Vector3i c = cell_of(kept[i]);
    grid[CellKey(c.x(), c.y(), c.z())].push_back(static_cast<std::int32_t>(i));
  }
  std::vector<std::int32_t> order = candidates;
  std::mt19937_64 rng(seed);
  for (std::size_t i = order.size(); i > 1; --i) {  // Fisher-Yates with our own index draw
    const std::size_t j = static_cast<std::size_t>(rng() % i);
    std::swap(order[i - 1], order[j]);
  }
  for (std::int32_t idx : order) {
    const Eigen::Vector3f& p = points[idx];
    const Eigen::Vector3i c = cell_of(p);
    bool free = true;
    for (int dz = -1; dz <= 1 && free; ++dz)
      for (int dy = -1; dy <= 1 && free; ++dy)
        for (int dx = -1; dx <= 1 && free; ++dx) {
          auto it = grid.find(CellKey(c.x() + dx, c.y() + dy, c.z() + dz));
          if (it == grid.end()) continue;
          for (std::int32_t k : it->second)
            if ((kept[k] - p).squaredNorm() < r2) {
              free = false;
              break;
            }
        }
    if (!free) continue;
    grid[CellKey(c.x(), c.y(), c.z())].push_back(static_cast<std::int32_t>(kept.size()));
    kept.push_back(p);
  }
  return kept;
}

}  // namespace

Status DeformationGraph::Impl::Rebuild() {
  const std::size_t m = nodes.size();
  // Spatial hash with cells of twice the node spacing: the 8-9 nearest nodes of a surface point
  // then usually lie within the first ring (27 cells).
  cell = static_cast<float>(2.0 * options.node_spacing);
  std::uint32_t table = 64;
  while (table < 2 * m) table <<= 1;
  table_mask = table - 1;
  const float inv = 1.f / cell;
  std::vector<std::uint32_t> bucket_of(m);
  bucket_start.assign(table + 1, 0);
  for (std::size_t i = 0; i < m; ++i) {
    const auto& p = nodes[i];
    bucket_of[i] = kernels::HashCell(kernels::CellCoord(p.x(), inv), kernels::CellCoord(p.y(), inv),
                                     kernels::CellCoord(p.z(), inv), table_mask);
    ++bucket_start[bucket_of[i] + 1];
  }
  for (std::uint32_t b = 0; b < table; ++b) bucket_start[b + 1] += bucket_start[b];
  bucket_items.assign(m, 0);
  std::vector<std::int32_t> fill(bucket_start.begin(), bucket_start.end() - 1);
  for (std::size_t i = 0; i < m; ++i) bucket_items[fill[bucket_of[i]]++] = static_cast<std::int32_t>(i);

  // Edges: k nearest other nodes within the edge radius, symmetrised.
  const kernels::NodeGridView view = HostView();
  const int ke = options.edges_per_node;
  const float reach2 = static_cast<float>(options.edge_reach() * options.edge_reach());
  const float inv_two_s2 = static_cast<float>(1.0 / (2.0 * options.sigma() * options.sigma()));
  std::vector<std::int32_t> nbr(m * ke, -1);
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, m, 256), [&](const auto& r) {
      std::int32_t ids[kMaxNodesPerPoint];
      float d2[kMaxNodesPerPoint];
      for (std::size_t i = r.begin(); i < r.end(); ++i) {
        const int c = kernels::KnnQuery(view, view.nodes[i], ke, reach2, static_cast<std::int32_t>(i), ids, d2);
        for (int j = 0; j < c; ++j) nbr[i * ke + j] = ids[j];
      }
    });
  });
  std::vector<std::pair<std::int32_t, std::int32_t>> pairs;
  pairs.reserve(m * ke);
  for (std::size_t i = 0; i < m; ++i)
    for (int j = 0; j < ke; ++j) {
      const std::int32_t o = nbr[i * ke + j];
      if (o < 0) continue;
      const auto a = static_cast<std::int32_t>(i);
      pairs.emplace_back(std::min(a, o), std::max(a, o));
    }
  std::sort(pairs.begin(), pairs.end());
  pairs.erase(std::unique(pairs.begin(), pairs.end()), pairs.end());
  edges.resize(pairs.size());
  for (std::size_t e = 0; e < pairs.size(); ++e) {
    const float d2 = (nodes[pairs[e].first] - nodes[pairs[e].second]).squaredNorm();
    edges[e] = {pairs[e].first, pairs[e].second, std::exp(-d2 * inv_two_s2)};
  }

  // Backend copies.
  NRSLAM_RETURN_IF_ERROR(dev_nodes.Upload(std::span<const Float3>(reinterpret_cast<const Float3*>(nodes.data()), m)));
  NRSLAM_RETURN_IF_ERROR(dev_start.Upload(bucket_start));
  NRSLAM_RETURN_IF_ERROR(dev_items.Upload(bucket_items));
  return Status::Ok();
}

DeformationGraph::DeformationGraph() : impl_(std::make_unique<Impl>()) {}
DeformationGraph::~DeformationGraph() = default;
DeformationGraph::DeformationGraph(DeformationGraph&&) noexcept = default;
DeformationGraph& DeformationGraph::operator=(DeformationGraph&&) noexcept = default;

Expected<DeformationGraph> DeformationGraph::Build(const Context& ctx, std::span<const Eigen::Vector3f> points,
                                                   const DeformationGraphOptions& options) {
  if (!ctx.valid()) return InvalidArgument("DeformationGraph::Build: empty Context");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  NRSLAM_RETURN_IF_ERROR(CheckPoints(points, "DeformationGraph::Build"));
  NRSLAM_RETURN_IF_ERROR(CheckExtent(points, options.node_spacing, "DeformationGraph::Build"));

  DeformationGraph g;
  Impl& im = *g.impl_;
  im.ctx = ctx;
  im.options = options;
  static std::atomic<std::uint64_t> next_id{1};
  im.id = next_id.fetch_add(1);
  auto b1 = Buffer<Float3>::Create(ctx, 0);
  auto b2 = Buffer<std::int32_t>::Create(ctx, 0);
  auto b3 = Buffer<std::int32_t>::Create(ctx, 0);
  if (!b1.ok()) return b1.status();
  if (!b2.ok()) return b2.status();
  if (!b3.ok()) return b3.status();
  im.dev_nodes = std::move(b1).value();
  im.dev_start = std::move(b2).value();
  im.dev_items = std::move(b3).value();

  if (options.sampling == NodeSampling::kVoxelGrid) {
    im.nodes = SampleVoxelGrid(ctx, points, options.node_spacing);
  } else {
    std::vector<std::int32_t> all(points.size());
    std::iota(all.begin(), all.end(), 0);
    im.nodes = SamplePoissonDisk(points, all, {}, options.node_spacing, options.seed);
  }
  if (static_cast<int>(im.nodes.size()) < options.nodes_per_point)
    return InvalidArgument("DeformationGraph::Build: " + std::to_string(im.nodes.size()) +
                           " node(s) sampled at spacing " + std::to_string(options.node_spacing) +
                           " m, fewer than DeformationGraphOptions.nodes_per_point = " +
                           std::to_string(options.nodes_per_point));
  NRSLAM_RETURN_IF_ERROR(im.Rebuild());
  return g;
}

Expected<int> DeformationGraph::AddNodesForUncoveredPoints(std::span<const Eigen::Vector3f> points) {
  Impl& im = *impl_;
  if (!im.ctx.valid()) return FailedPrecondition("AddNodesForUncoveredPoints on a graph that was not built");
  if (points.empty()) return 0;
  NRSLAM_RETURN_IF_ERROR(CheckPoints(points, "DeformationGraph::AddNodesForUncoveredPoints"));
  NRSLAM_RETURN_IF_ERROR(CheckExtent(points, im.options.node_spacing, "DeformationGraph::AddNodesForUncoveredPoints"));
  const kernels::NodeGridView view = im.HostView();
  const float cov2 = static_cast<float>(im.options.coverage() * im.options.coverage());
  std::vector<std::uint8_t> uncovered(points.size(), 0);
  im.ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, points.size(), 1024), [&](const auto& r) {
      std::int32_t id = -1;
      float d2 = 0.f;
      for (std::size_t i = r.begin(); i < r.end(); ++i) {
        const Float3 p = ToFloat3(points[i]);
        uncovered[i] = kernels::KnnQuery(view, p, 1, cov2, -1, &id, &d2) == 0;
      }
    });
  });
  std::vector<std::int32_t> cand;
  for (std::size_t i = 0; i < points.size(); ++i)
    if (uncovered[i]) cand.push_back(static_cast<std::int32_t>(i));
  if (cand.empty()) return 0;
  const std::size_t before = im.nodes.size();
  im.nodes = SamplePoissonDisk(points, cand, im.nodes, im.options.node_spacing, im.options.seed + before);
  NRSLAM_RETURN_IF_ERROR(im.Rebuild());
  return static_cast<int>(im.nodes.size() - before);
}

Expected<Skinning> DeformationGraph::ComputeSkinning(const Buffer<Float3>& points) const {
  const Impl& im = *impl_;
  if (!im.ctx.valid()) return FailedPrecondition("ComputeSkinning on a graph that was not built");
  const int k = im.options.nodes_per_point;
  if (k > num_nodes())
    return InvalidArgument("ComputeSkinning: nodes_per_point = " + std::to_string(k) + " exceeds the " +
                           std::to_string(num_nodes()) + " nodes of the graph");
  if (points.has_context() && points.memory() != im.dev_nodes.memory())
    return InvalidArgument("ComputeSkinning: the points are in " +
                           std::string(points.memory() == MemoryKind::kCuda ? "CUDA" : "host") +
                           " memory but the graph lives on backend " + std::string(ToString(im.ctx.backend())));
  Skinning s;
  s.k = k;
  s.num_points = points.size();
  s.num_nodes = im.nodes.size();
  s.graph_id = im.id;
  auto ids = Buffer<std::int32_t>::Create(im.ctx, points.size() * k);
  if (!ids.ok()) return ids.status();
  auto w = Buffer<float>::Create(im.ctx, points.size() * k);
  if (!w.ok()) return w.status();
  s.node_index = std::move(ids).value();
  s.weight = std::move(w).value();
  if (points.empty()) return s;

  backends::SkinningResult r;
  NRSLAM_RETURN_IF_ERROR(im.RunSkinning(points, s, kernels::CellFilterView{}, &r));
  if (r.first_nonfinite >= 0)
    return InvalidArgument("ComputeSkinning: point " + std::to_string(r.first_nonfinite) +
                           " has non-finite coordinates");
  s.num_unbound = r.num_unbound;
  return s;
}

backends::SkinningArgs DeformationGraph::Impl::SkinArgs(const kernels::NodeGridView& grid, const Float3* pts,
                                                        std::size_t n, int k, std::int32_t* ids, float* w) const {
  backends::SkinningArgs a;
  a.grid = grid;
  a.points = pts;
  a.num_points = n;
  a.k = k;
  const double sup = options.support();
  a.max_d2 = static_cast<float>(sup * sup);
  a.inv_two_sigma2 = static_cast<float>(1.0 / (2.0 * options.sigma() * options.sigma()));
  a.min_weight = static_cast<float>(options.min_weight);
  a.continuous = options.continuous_weights;
  a.out_ids = ids;
  a.out_w = w;
  return a;
}

Status DeformationGraph::Impl::RunSkinning(const Buffer<Float3>& points, Skinning& s,
                                           const kernels::CellFilterView& filter,
                                           backends::SkinningResult* r) const {
  backends::SkinningArgs a =
      SkinArgs(BackendView(), points.data(), points.size(), s.k, s.node_index.data(), s.weight.data());
  a.filter = filter;
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) return backends::cuda::ComputeSkinning(ctx, a, r);
#endif
  return backends::cpu::ComputeSkinning(ctx, a, r);
}

Expected<std::size_t> DeformationGraph::UpdateSkinning(const Buffer<Float3>& points, Skinning& s) const {
  const Impl& im = *impl_;
  constexpr const char* kFn = "DeformationGraph::UpdateSkinning";
  if (!im.ctx.valid()) return FailedPrecondition(std::string(kFn) + " on a graph that was not built");
  const bool same_graph = s.graph_id == im.id && s.k == im.options.nodes_per_point &&
                          s.num_nodes <= im.nodes.size() && s.node_index.size() == s.num_points * s.k &&
                          s.weight.size() == s.num_points * s.k;
  if (!same_graph || s.num_points != points.size()) {
    if (same_graph)
      return InvalidArgument(std::string(kFn) + ": the skinning covers " + std::to_string(s.num_points) +
                             " points but " + std::to_string(points.size()) + " were given");
    auto full = ComputeSkinning(points);
    if (!full.ok()) return full.status();
    s = std::move(full).value();
    return points.size();
  }
  if (points.has_context() && points.memory() != im.dev_nodes.memory())
    return InvalidArgument(std::string(kFn) + ": the points are not in the memory of the graph's backend");
  if (s.num_nodes == im.nodes.size() || points.empty()) {
    s.num_nodes = im.nodes.size();
    return std::size_t{0};
  }
  // Mark every cell (the grid's cells, hashed into a table) within the support radius of a new
  // node: a point elsewhere cannot have a new node among its neighbours.
  const float cell = im.cell;
  const double sup = im.options.support();
  const int rings = static_cast<int>(std::ceil(sup / cell));
  const std::size_t added = im.nodes.size() - s.num_nodes;
  std::uint32_t table = 1024;
  const std::size_t cells = added * static_cast<std::size_t>((2 * rings + 1) * (2 * rings + 1) * (2 * rings + 1));
  while (table < 4 * cells && table < (1u << 24)) table <<= 1;
  std::vector<std::uint8_t> marked(table, 0);
  const float inv = 1.f / cell;
  for (std::size_t i = s.num_nodes; i < im.nodes.size(); ++i) {
    const auto& q = im.nodes[i];
    const int cx = kernels::CellCoord(q.x(), inv), cy = kernels::CellCoord(q.y(), inv),
              cz = kernels::CellCoord(q.z(), inv);
    for (int dz = -rings; dz <= rings; ++dz)
      for (int dy = -rings; dy <= rings; ++dy)
        for (int dx = -rings; dx <= rings; ++dx) marked[kernels::HashCell(cx + dx, cy + dy, cz + dz, table - 1)] = 1;
  }
  auto dev = Buffer<std::uint8_t>::Create(im.ctx, table);
  if (!dev.ok()) return dev.status();
  NRSLAM_RETURN_IF_ERROR(dev->Upload(std::span<const std::uint8_t>(marked)));
  kernels::CellFilterView f;
  f.marked = dev->data();
  f.mask = table - 1;
  f.inv_cell = inv;
  backends::SkinningResult r;
  NRSLAM_RETURN_IF_ERROR(im.RunSkinning(points, s, f, &r));
  if (r.first_nonfinite >= 0)
    return InvalidArgument(std::string(kFn) + ": point " + std::to_string(r.first_nonfinite) +
                           " has non-finite coordinates");
  s.num_unbound = s.num_unbound + r.num_unbound - r.num_unbound_before;
  s.num_nodes = im.nodes.size();
  return r.num_recomputed;
}

std::uint64_t DeformationGraph::id() const { return impl_->id; }

Expected<Skinning> DeformationGraph::ComputeSkinning(std::span<const Eigen::Vector3f> points) const {
  if (!impl_->ctx.valid()) return FailedPrecondition("ComputeSkinning on a graph that was not built");
  auto buf = UploadPoints(impl_->ctx, points);
  if (!buf.ok()) return buf.status();
  return ComputeSkinning(*buf);
}

Status DeformationGraph::ComputeSkinningOnHost(std::span<const Eigen::Vector3f> points,
                                               std::vector<std::int32_t>* node_index, std::vector<float>* weight,
                                               std::size_t* num_unbound) const {
  constexpr const char* kFn = "DeformationGraph::ComputeSkinningOnHost";
  const Impl& im = *impl_;
  if (!im.ctx.valid()) return FailedPrecondition(std::string(kFn) + " on a graph that was not built");
  if (node_index == nullptr || weight == nullptr)
    return InvalidArgument(std::string(kFn) + ": null output array");
  const int k = im.options.nodes_per_point;
  if (k > num_nodes())
    return InvalidArgument(std::string(kFn) + ": nodes_per_point = " + std::to_string(k) + " exceeds the " +
                           std::to_string(num_nodes()) + " nodes of the graph");
  std::vector<std::int32_t> ids(points.size() * static_cast<std::size_t>(k));
  std::vector<float> w(ids.size());
  backends::SkinningResult r;
  if (!points.empty()) {
    const backends::SkinningArgs a = im.SkinArgs(im.HostView(), reinterpret_cast<const Float3*>(points.data()),
                                                 points.size(), k, ids.data(), w.data());
    NRSLAM_RETURN_IF_ERROR(backends::cpu::ComputeSkinning(im.ctx, a, &r));
    if (r.first_nonfinite >= 0)
      return InvalidArgument(std::string(kFn) + ": point " + std::to_string(r.first_nonfinite) +
                             " has non-finite coordinates");
  }
  *node_index = std::move(ids);
  *weight = std::move(w);
  if (num_unbound) *num_unbound = r.num_unbound;
  return Status::Ok();
}

Status DeformationGraph::InverseWarpOnHost(std::span<const Eigen::Vector3f> world, std::span<const Float3> displacements,
                                           int iterations, std::vector<Eigen::Vector3f>* canonical,
                                           std::vector<std::int32_t>* node_index, std::vector<float>* weight) const {
  constexpr const char* kFn = "DeformationGraph::InverseWarpOnHost";
  const Impl& im = *impl_;
  if (!im.ctx.valid()) return FailedPrecondition(std::string(kFn) + " on a graph that was not built");
  if (canonical == nullptr || node_index == nullptr || weight == nullptr)
    return InvalidArgument(std::string(kFn) + ": null output array");
  if (iterations < 0) return InvalidArgument(std::string(kFn) + ": iterations = " + std::to_string(iterations) + " < 0");
  if (displacements.size() != im.nodes.size())
    return InvalidArgument(std::string(kFn) + ": " + std::to_string(displacements.size()) +
                           " displacements for a graph of " + std::to_string(im.nodes.size()) + " nodes");
  for (std::size_t i = 0; i < displacements.size(); ++i) {
    const Float3 d = displacements[i];
    if (!std::isfinite(d.x) || !std::isfinite(d.y) || !std::isfinite(d.z))
      return InvalidArgument(std::string(kFn) + ": the displacement of node " + std::to_string(i) + " is not finite");
  }
  const int k = im.options.nodes_per_point;
  if (k > num_nodes())
    return InvalidArgument(std::string(kFn) + ": nodes_per_point = " + std::to_string(k) + " exceeds the " +
                           std::to_string(num_nodes()) + " nodes of the graph");
  std::vector<Eigen::Vector3f> x(world.size());
  std::vector<std::int32_t> ids(world.size() * static_cast<std::size_t>(k));
  std::vector<float> w(ids.size());
  if (!world.empty()) {
    backends::InverseWarpArgs a;
    a.skin = im.SkinArgs(im.HostView(), reinterpret_cast<const Float3*>(world.data()), world.size(), k, ids.data(),
                         w.data());
    a.displacements = displacements.data();
    a.iterations = iterations;
    a.canonical = reinterpret_cast<Float3*>(x.data());
    backends::SkinningResult r;
    NRSLAM_RETURN_IF_ERROR(backends::cpu::InverseWarp(im.ctx, a, &r));
    if (r.first_nonfinite >= 0)
      return InvalidArgument(std::string(kFn) + ": point " + std::to_string(r.first_nonfinite) +
                             " has non-finite coordinates");
  }
  *canonical = std::move(x);
  *node_index = std::move(ids);
  *weight = std::move(w);
  return Status::Ok();
}

const Context& DeformationGraph::context() const { return impl_->ctx; }
const DeformationGraphOptions& DeformationGraph::options() const { return impl_->options; }
int DeformationGraph::num_nodes() const { return static_cast<int>(impl_->nodes.size()); }
const std::vector<Eigen::Vector3f>& DeformationGraph::nodes() const { return impl_->nodes; }
const Buffer<Float3>& DeformationGraph::device_nodes() const { return impl_->dev_nodes; }
const std::vector<GraphEdge>& DeformationGraph::edges() const { return impl_->edges; }

// ---- warps -------------------------------------------------------------------------------------

namespace {
Status CheckSame(const Skinning& s, MemoryKind mem, std::size_t size, std::size_t expected, const char* what,
                 const char* fn) {
  if (mem != s.node_index.memory())
    return InvalidArgument(std::string(fn) + ": " + what + " is not in the memory of the skinning's backend");
  if (size != expected)
    return InvalidArgument(std::string(fn) + ": " + what + " has " + std::to_string(size) + " elements, expected " +
                           std::to_string(expected));
  return Status::Ok();
}
}  // namespace

Status WarpPoints(const Skinning& skinning, const Buffer<Float3>& points, const Buffer<Float3>& node_displacements,
                  Buffer<Float3>& out) {
  constexpr const char* kFn = "WarpPoints";
  if (!skinning.node_index.has_context()) return InvalidArgument("WarpPoints: the skinning is empty");
  NRSLAM_RETURN_IF_ERROR(CheckSame(skinning, points.memory(), points.size(), skinning.num_points, "points", kFn));
  NRSLAM_RETURN_IF_ERROR(CheckSame(skinning, node_displacements.memory(), node_displacements.size(),
                                   skinning.num_nodes, "node_displacements", kFn));
  const Context& ctx = skinning.node_index.context();
  if (!out.has_context()) {
    auto b = Buffer<Float3>::Create(ctx, points.size());
    if (!b.ok()) return b.status();
    out = std::move(b).value();
  }
  if (out.memory() != skinning.node_index.memory())
    return InvalidArgument("WarpPoints: out is not in the memory of the skinning's backend");
  if (out.data() == points.data() && !points.empty()) return InvalidArgument("WarpPoints: out aliases points");
  NRSLAM_RETURN_IF_ERROR(out.Resize(points.size()));
  if (points.empty()) return Status::Ok();
  backends::WarpArgs a;
  a.points = points.data();
  a.num_points = points.size();
  a.ids = skinning.node_index.data();
  a.w = skinning.weight.data();
  a.k = skinning.k;
  a.displacements = node_displacements.data();
  a.out_points = out.data();
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) return backends::cuda::WarpPoints(ctx, a);
#endif
  return backends::cpu::WarpPoints(ctx, a);
}

Status WarpPointsAndNormals(const Skinning& skinning, const Buffer<Float3>& points, const Buffer<Float3>& normals,
                            const Buffer<DualQuaternion>& node_transforms, Buffer<Float3>& out_points,
                            Buffer<Float3>& out_normals) {
  constexpr const char* kFn = "WarpPointsAndNormals";
  if (!skinning.node_index.has_context()) return InvalidArgument("WarpPointsAndNormals: the skinning is empty");
  NRSLAM_RETURN_IF_ERROR(CheckSame(skinning, points.memory(), points.size(), skinning.num_points, "points", kFn));
  const bool with_normals = !normals.empty();
  if (with_normals)
    NRSLAM_RETURN_IF_ERROR(CheckSame(skinning, normals.memory(), normals.size(), skinning.num_points, "normals", kFn));
  NRSLAM_RETURN_IF_ERROR(CheckSame(skinning, node_transforms.memory(), node_transforms.size(), skinning.num_nodes,
                                   "node_transforms", kFn));
  const Context& ctx = skinning.node_index.context();
  for (Buffer<Float3>* o : {&out_points, &out_normals}) {
    if (!o->has_context()) {
      auto b = Buffer<Float3>::Create(ctx, 0);
      if (!b.ok()) return b.status();
      *o = std::move(b).value();
    }
    if (o->memory() != skinning.node_index.memory())
      return InvalidArgument("WarpPointsAndNormals: an output is not in the memory of the skinning's backend");
  }
  if ((out_points.data() == points.data() && !points.empty()) ||
      (with_normals && out_normals.data() == normals.data()))
    return InvalidArgument("WarpPointsAndNormals: an output aliases an input");
  NRSLAM_RETURN_IF_ERROR(out_points.Resize(points.size()));
  NRSLAM_RETURN_IF_ERROR(out_normals.Resize(with_normals ? points.size() : 0));
  if (points.empty()) return Status::Ok();
  backends::WarpArgs a;
  a.points = points.data();
  a.normals = with_normals ? normals.data() : nullptr;
  a.num_points = points.size();
  a.ids = skinning.node_index.data();
  a.w = skinning.weight.data();
  a.k = skinning.k;
  a.transforms = node_transforms.data();
  a.out_points = out_points.data();
  a.out_normals = with_normals ? out_normals.data() : nullptr;
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) return backends::cuda::WarpDualQuaternion(ctx, a);
#endif
  return backends::cpu::WarpDualQuaternion(ctx, a);
}

Expected<Buffer<Float3>> UploadPoints(const Context& ctx, std::span<const Eigen::Vector3f> points) {
  if (!ctx.valid()) return InvalidArgument("UploadPoints: empty Context");
  return Buffer<Float3>::FromHost(ctx, std::span<const Float3>(reinterpret_cast<const Float3*>(points.data()),
                                                               points.size()));
}

Expected<std::vector<Eigen::Vector3f>> DownloadPoints(const Buffer<Float3>& points) {
  std::vector<Eigen::Vector3f> out(points.size());
  if (points.empty()) return out;
  NRSLAM_RETURN_IF_ERROR(points.Download(std::span<Float3>(reinterpret_cast<Float3*>(out.data()), out.size())));
  return out;
}

}  // namespace nrslam
