#include <catch2/catch.hpp>
#include <algorithm>
#include <cmath>
#include <numeric>

#include "nrslam/nrslam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

struct Bound {
  std::vector<std::int32_t> ids;
  std::vector<float> w;
};

Bound HostSkinning(const Skinning& s) {
  return {s.node_index.ToHost().value(), s.weight.ToHost().value()};
}

std::vector<Eigen::Vector3f> Warp(const Skinning& s, const Buffer<Float3>& pts, const std::vector<Eigen::Vector3f>& d) {
  const Context& ctx = s.node_index.context();
  auto disp = UploadPoints(ctx, d).value();
  Buffer<Float3> out;
  REQUIRE(WarpPoints(s, pts, disp, out).ok());
  return DownloadPoints(out).value();
}

// Brute-force k nearest nodes within `radius`, ascending.
std::vector<int> BruteKnn(const std::vector<Eigen::Vector3f>& nodes, const Eigen::Vector3f& p, int k, float radius) {
  std::vector<std::pair<float, int>> d;
  for (int i = 0; i < static_cast<int>(nodes.size()); ++i) {
    const float d2 = (nodes[i] - p).squaredNorm();
    if (d2 <= radius * radius) d.emplace_back(d2, i);
  }
  std::sort(d.begin(), d.end());
  std::vector<int> out;
  for (int j = 0; j < std::min<int>(k, d.size()); ++j) out.push_back(d[j].second);
  return out;
}

}  // namespace

TEST_CASE("graph build covers every point and respects the sampling rules", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(20000, 0.08f, 0.06f, 1);
  for (NodeSampling sampling : {NodeSampling::kVoxelGrid, NodeSampling::kPoissonDisk}) {
    DYNAMIC_SECTION("sampling " << ToString(sampling)) {
      DeformationGraphOptions o;
      o.sampling = sampling;
      auto g = DeformationGraph::Build(ctx, pts, o);
      REQUIRE(g.ok());
      // An 80 x 60 mm sheet at 5 mm: a few hundred nodes.
      CHECK(g->num_nodes() > 100);
      CHECK(g->num_nodes() < 600);
      const auto& nodes = g->nodes();
      // Coverage: every point has a node within the coverage radius.
      float worst = 0;
      for (std::size_t i = 0; i < pts.size(); i += 7) {
        float best = 1e9f;
        for (const auto& n : nodes) best = std::min(best, (n - pts[i]).norm());
        worst = std::max(worst, best);
      }
      CHECK(worst <= o.coverage());
      if (sampling == NodeSampling::kPoissonDisk) {
        float closest = 1e9f;
        for (std::size_t a = 0; a < nodes.size(); ++a)
          for (std::size_t b = a + 1; b < nodes.size(); ++b) closest = std::min(closest, (nodes[a] - nodes[b]).norm());
        CHECK(closest >= o.node_spacing * (1 - 1e-5));
        CHECK(worst <= o.node_spacing);
      }
      // Nodes are input points.
      for (std::size_t i = 0; i < nodes.size(); i += 13) {
        float best = 1e9f;
        for (const auto& p : pts) best = std::min(best, (p - nodes[i]).norm());
        CHECK(best == 0.f);
      }
      // Edges: a < b, within the edge radius, Gaussian weights, every node linked.
      std::vector<int> degree(nodes.size(), 0);
      const double s2 = o.sigma() * o.sigma();
      for (const auto& e : g->edges()) {
        REQUIRE(e.a < e.b);
        const double d = (nodes[e.a] - nodes[e.b]).norm();
        CHECK(d <= o.edge_reach() * (1 + 1e-6));
        CHECK(e.weight == Approx(std::exp(-d * d / (2 * s2))).epsilon(1e-4));
        ++degree[e.a];
        ++degree[e.b];
      }
      CHECK(*std::min_element(degree.begin(), degree.end()) >= 1);
    }
  }
}

TEST_CASE("skinning gives the exact k nearest nodes with normalised Gaussian weights", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(5000, 0.06f, 0.04f, 2);
  DeformationGraphOptions o;
  o.min_weight = 0;  // keep every slot so that slots can be compared with brute force
  o.continuous_weights = false;  // the plain Gaussian of the seed's eq. 2
  auto g = DeformationGraph::Build(ctx, pts, o).value();
  auto s = g.ComputeSkinning(pts).value();
  REQUIRE(s.k == 8);
  CHECK(s.num_unbound == 0);
  const Bound b = HostSkinning(s);
  const float inv2s2 = static_cast<float>(1 / (2 * o.sigma() * o.sigma()));
  for (std::size_t i = 0; i < pts.size(); i += 3) {
    const auto ref = BruteKnn(g.nodes(), pts[i], s.k, static_cast<float>(o.support()));
    float sum = 0;
    int used = 0;
    for (int j = 0; j < s.k; ++j) {
      const float w = b.w[i * s.k + j];
      CHECK(w >= 0.f);
      sum += w;
      if (b.ids[i * s.k + j] >= 0) ++used;
    }
    CHECK(sum == Approx(1.f).epsilon(1e-5));
    REQUIRE(used == static_cast<int>(ref.size()));
    for (int j = 0; j < used; ++j) CHECK(b.ids[i * s.k + j] == ref[j]);
    // Weight ratios follow the Gaussian of the distances.
    const float d0 = (g.nodes()[ref[0]] - pts[i]).squaredNorm();
    for (int j = 1; j < used; ++j) {
      const float dj = (g.nodes()[ref[j]] - pts[i]).squaredNorm();
      CHECK(b.w[i * s.k + j] / b.w[i * s.k] == Approx(std::exp(-(dj - d0) * inv2s2)).epsilon(1e-4));
    }
  }
}

TEST_CASE("host skinning equals the backend's skinning and rejects bad input", "[graph]") {
  const Context ctx = test::CpuContext();
  auto pts = test::SheetPoints(6000, 0.06f, 0.04f, 4);
  for (int i = 0; i < 7; ++i) pts.push_back({1.f + i, 1.f, 1.f});  // far away: unbound
  auto g = DeformationGraph::Build(ctx, std::span<const Eigen::Vector3f>(pts).first(6000)).value();
  const Bound ref = HostSkinning(g.ComputeSkinning(pts).value());
  std::vector<std::int32_t> ids;
  std::vector<float> w;
  std::size_t unbound = 0;
  REQUIRE(g.ComputeSkinningOnHost(pts, &ids, &w, &unbound).ok());
  CHECK(unbound == 7);
  CHECK(ids == ref.ids);
  CHECK(w == ref.w);
  REQUIRE(g.ComputeSkinningOnHost({}, &ids, &w).ok());
  CHECK(ids.empty());
  CHECK(w.empty());
  auto bad = pts;
  bad[4321].z() = std::numeric_limits<float>::infinity();
  const Status s = g.ComputeSkinningOnHost(bad, &ids, &w);
  REQUIRE(s.code() == StatusCode::kInvalidArgument);
  CHECK(s.message().find("point 4321") != std::string::npos);
  CHECK(g.ComputeSkinningOnHost(pts, nullptr, &w).code() == StatusCode::kInvalidArgument);
  CHECK(DeformationGraph{}.ComputeSkinningOnHost(pts, &ids, &w).code() == StatusCode::kFailedPrecondition);
}

TEST_CASE("InverseWarpOnHost is the fixed point of the displacement warp, one pass", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(3000, 0.06f, 0.04f, 21);
  auto g = DeformationGraph::Build(ctx, pts).value();
  // A smooth displacement field of up to 2 mm on the nodes; world points = canonical + warp.
  std::vector<Float3> d(g.num_nodes());
  for (int i = 0; i < g.num_nodes(); ++i) {
    const Eigen::Vector3f& n = g.nodes()[i];
    d[i] = {0.002f * std::sin(40.f * n.x()), 0.0015f * std::cos(30.f * n.y()), 0.001f * std::sin(25.f * (n.x() + n.y()))};
  }
  std::vector<Eigen::Vector3f> canon(pts.begin(), pts.begin() + 700), world(canon.size());
  {
    std::vector<std::int32_t> ids;
    std::vector<float> w;
    REQUIRE(g.ComputeSkinningOnHost(canon, &ids, &w).ok());
    const int k = g.options().nodes_per_point;
    for (std::size_t p = 0; p < canon.size(); ++p) {
      Eigen::Vector3d o = Eigen::Vector3d::Zero();
      for (int s = 0; s < k; ++s)
        if (ids[p * k + s] >= 0) {
          const Float3 di = d[ids[p * k + s]];
          o += static_cast<double>(w[p * k + s]) * Eigen::Vector3d(di.x, di.y, di.z);
        }
      world[p] = canon[p] + o.cast<float>();
    }
  }
  for (int iterations : {0, 1, 3, 6}) {
    INFO("iterations " << iterations);
    std::vector<Eigen::Vector3f> x;
    std::vector<std::int32_t> ids;
    std::vector<float> w;
    REQUIRE(g.InverseWarpOnHost(world, d, iterations, &x, &ids, &w).ok());
    // The reference: iterations + 1 skinnings with the updates in between, point set at a time.
    std::vector<Eigen::Vector3f> xr = world;
    std::vector<std::int32_t> rid;
    std::vector<float> rw;
    const int k = g.options().nodes_per_point;
    for (int it = 0; it <= iterations; ++it) {
      REQUIRE(g.ComputeSkinningOnHost(xr, &rid, &rw).ok());
      if (it == iterations) break;
      for (std::size_t p = 0; p < xr.size(); ++p) {
        Eigen::Vector3d o = Eigen::Vector3d::Zero();
        for (int s = 0; s < k; ++s)
          if (rid[p * k + s] >= 0) {
            const Float3 di = d[rid[p * k + s]];
            o += static_cast<double>(rw[p * k + s]) * Eigen::Vector3d(di.x, di.y, di.z);
          }
        xr[p] = world[p] - o.cast<float>();
      }
    }
    CHECK(x == xr);  // bit for bit
    CHECK(ids == rid);
    CHECK(w == rw);
    // Converges to the canonical points (the warp is a contraction here).
    double worst = 0;
    for (std::size_t p = 0; p < x.size(); ++p) worst = std::max(worst, static_cast<double>((x[p] - canon[p]).norm()));
    if (iterations == 0) CHECK(worst > 5e-4);
    if (iterations == 6) CHECK(worst < 2e-5);
  }
  // Bad input: named, nothing written.
  std::vector<Eigen::Vector3f> x{{1, 2, 3}};
  std::vector<std::int32_t> ids{7};
  std::vector<float> w{0.5f};
  auto bad = world;
  bad[123].y() = std::numeric_limits<float>::quiet_NaN();
  Status s = g.InverseWarpOnHost(bad, d, 3, &x, &ids, &w);
  REQUIRE(s.code() == StatusCode::kInvalidArgument);
  CHECK(s.message().find("point 123") != std::string::npos);
  CHECK(x.size() == 1);
  s = g.InverseWarpOnHost(world, std::span<const Float3>(d).first(d.size() - 1), 3, &x, &ids, &w);
  CHECK(s.code() == StatusCode::kInvalidArgument);
  CHECK(s.message().find("displacements") != std::string::npos);
  CHECK(g.InverseWarpOnHost(world, d, -1, &x, &ids, &w).code() == StatusCode::kInvalidArgument);
  auto bad_d = d;
  bad_d[17].z = std::numeric_limits<float>::infinity();
  s = g.InverseWarpOnHost(world, bad_d, 3, &x, &ids, &w);
  CHECK(s.code() == StatusCode::kInvalidArgument);
  CHECK(s.message().find("node 17") != std::string::npos);
  CHECK(x.size() == 1);
  CHECK(g.InverseWarpOnHost(world, d, 3, nullptr, &ids, &w).code() == StatusCode::kInvalidArgument);
  CHECK(DeformationGraph{}.InverseWarpOnHost(world, d, 3, &x, &ids, &w).code() == StatusCode::kFailedPrecondition);
  REQUIRE(g.InverseWarpOnHost({}, d, 3, &x, &ids, &w).ok());
  CHECK(x.empty());
}

TEST_CASE("continuous weights are the Gaussian lowered by the (k+1)-th node's", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(5000, 0.06f, 0.04f, 12);
  DeformationGraphOptions o;
  o.min_weight = 0;
  auto g = DeformationGraph::Build(ctx, pts, o).value();
  const Bound b = HostSkinning(g.ComputeSkinning(pts).value());
  const float inv2s2 = static_cast<float>(1 / (2 * o.sigma() * o.sigma()));
  const float sup2 = static_cast<float>(o.support() * o.support());
  for (std::size_t i = 0; i < pts.size(); i += 5) {
    const auto ref = BruteKnn(g.nodes(), pts[i], 9, static_cast<float>(o.support()));
    REQUIRE(ref.size() >= 8);
    auto gauss = [&](float d2) { return std::exp(-d2 * inv2s2); };
    const float g_next = ref.size() == 9 ? gauss((g.nodes()[ref[8]] - pts[i]).squaredNorm()) : 0.f;
    const float floor_g = std::max(g_next, gauss(sup2));
    std::vector<float> expect;
    for (int j = 0; j < 8; ++j) expect.push_back(std::max(0.f, gauss((g.nodes()[ref[j]] - pts[i]).squaredNorm()) - floor_g));
    const float sum = std::accumulate(expect.begin(), expect.end(), 0.f);
    int slot = 0;
    for (int j = 0; j < 8; ++j) {
      if (expect[j] / sum < 1e-6f) continue;
      REQUIRE(b.ids[i * 8 + slot] == ref[j]);
      CHECK(b.w[i * 8 + slot] == Approx(expect[j] / sum).margin(2e-5));
      ++slot;
    }
  }
}

TEST_CASE("small weights are dropped and the rest renormalised", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(5000, 0.06f, 0.04f, 3);
  DeformationGraphOptions o;
  o.continuous_weights = false;
  o.min_weight = 0.05;
  auto g = DeformationGraph::Build(ctx, pts, o).value();
  const Bound b = HostSkinning(g.ComputeSkinning(pts).value());
  for (std::size_t i = 0; i < pts.size(); ++i) {
    float sum = 0;
    for (int j = 0; j < 8; ++j) {
      const float w = b.w[i * 8 + j];
      if (b.ids[i * 8 + j] < 0) CHECK(w == 0.f);
      else CHECK(w >= 0.05f * 0.999f);
      sum += w;
    }
    CHECK(sum == Approx(1.f).epsilon(1e-5));
  }
}

TEST_CASE("warps: zero displacement is identity, equal displacements translate", "[graph][warp]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(10000, 0.08f, 0.06f, 4);
  auto g = DeformationGraph::Build(ctx, pts).value();
  auto s = g.ComputeSkinning(pts).value();
  auto buf = UploadPoints(ctx, pts).value();
  const auto same = Warp(s, buf, std::vector<Eigen::Vector3f>(g.num_nodes(), Eigen::Vector3f::Zero()));
  for (std::size_t i = 0; i < pts.size(); ++i) CHECK(same[i] == pts[i]);
  const Eigen::Vector3f t(0.003f, -0.002f, 0.0015f);
  const auto moved = Warp(s, buf, std::vector<Eigen::Vector3f>(g.num_nodes(), t));
  float err = 0;
  for (std::size_t i = 0; i < pts.size(); ++i) err = std::max(err, (moved[i] - pts[i] - t).norm());
  CHECK(err < 1e-7f);
}

TEST_CASE("one rigid transform on every node moves points and normals rigidly", "[graph][warp]") {
  const Context ctx = test::CpuContext();
  std::vector<Eigen::Vector3f> normals;
  const auto pts = test::SheetPoints(10000, 0.08f, 0.06f, 5, &normals);
  auto g = DeformationGraph::Build(ctx, pts).value();
  auto s = g.ComputeSkinning(pts).value();
  const Eigen::Quaternionf q(Eigen::AngleAxisf(0.7f, Eigen::Vector3f(1, 2, 3).normalized()));
  const Eigen::Vector3f t(0.01f, 0.02f, -0.03f);
  // Includes a sign flip (q and -q are the same rotation): sign alignment must handle it.
  std::vector<DualQuaternion> dq(g.num_nodes(), MakeDualQuaternion(q, t));
  for (std::size_t i = 0; i < dq.size(); i += 2)
    for (int c = 0; c < 4; ++c) {
      dq[i].real[c] = -dq[i].real[c];
      dq[i].dual[c] = -dq[i].dual[c];
    }
  auto pb = UploadPoints(ctx, pts).value();
  auto nb = UploadPoints(ctx, normals).value();
  auto tb = Buffer<DualQuaternion>::FromHost(ctx, dq).value();
  Buffer<Float3> op, on;
  REQUIRE(WarpPointsAndNormals(s, pb, nb, tb, op, on).ok());
  const auto wp = DownloadPoints(op).value();
  const auto wn = DownloadPoints(on).value();
  float perr = 0, nerr = 0;
  for (std::size_t i = 0; i < pts.size(); ++i) {
    perr = std::max(perr, (wp[i] - (q * pts[i] + t)).norm());
    nerr = std::max(nerr, (wn[i] - q * normals[i]).norm());
  }
  CHECK(perr < 2e-6f);
  CHECK(nerr < 2e-6f);
  // Without normals.
  Buffer<Float3> none = Buffer<Float3>::Create(ctx, 0).value();
  REQUIRE(WarpPointsAndNormals(s, pb, none, tb, op, on).ok());
  CHECK(on.size() == 0);
}

TEST_CASE("blended normals stay unit and match finite-difference normals of the warped surface", "[graph][warp]") {
  const Context ctx = test::CpuContext();
  // A flat 80 x 60 mm sheet (normal +z) bent into a cylinder of radius 0.3 m about the y axis.
  const float rho = 0.3f, kappa = 1.f / rho, eps = 1e-4f;
  std::vector<Eigen::Vector3f> pts;
  for (float x = 0; x <= 0.08f; x += 0.0007f)
    for (float y = 0; y <= 0.06f; y += 0.0007f) pts.emplace_back(x, y, 0.f);
  auto g = DeformationGraph::Build(ctx, pts).value();
  auto bend = [&](const Eigen::Vector3f& p) {
    const float th = kappa * p.x();
    return Eigen::Vector3f(rho * std::sin(th) - p.z() * std::sin(th), p.y(), rho * (1 - std::cos(th)) + p.z() * std::cos(th));
  };
  std::vector<DualQuaternion> dq;
  for (const auto& c : g.nodes()) {
    const Eigen::Quaternionf R(Eigen::AngleAxisf(-kappa * c.x(), Eigen::Vector3f::UnitY()));
    // T_i(x) = R (x - c) + bend(c)
    dq.push_back(MakeDualQuaternion(R, bend(c) - R * c));
  }
  // Each probe point p with neighbours p + eps x, p + eps y.
  std::vector<Eigen::Vector3f> probe, probe_n;
  for (float x = 0.01f; x <= 0.07f; x += 0.0031f)
    for (float y = 0.01f; y <= 0.05f; y += 0.0029f) {
      const Eigen::Vector3f p(x, y, 0.f);
      probe.insert(probe.end(), {p, p + Eigen::Vector3f(eps, 0, 0), p + Eigen::Vector3f(0, eps, 0)});
      probe_n.insert(probe_n.end(), 3, Eigen::Vector3f::UnitZ());
    }
  auto s = g.ComputeSkinning(probe).value();
  auto pb = UploadPoints(ctx, probe).value();
  auto nb = UploadPoints(ctx, probe_n).value();
  auto tb = Buffer<DualQuaternion>::FromHost(ctx, dq).value();
  Buffer<Float3> op, on;
  REQUIRE(WarpPointsAndNormals(s, pb, nb, tb, op, on).ok());
  const auto wp = DownloadPoints(op).value();
  const auto wn = DownloadPoints(on).value();
  double worst_deg = 0, mean_deg = 0, worst_pos = 0;
  const std::size_t m = probe.size() / 3;
  for (std::size_t i = 0; i < m; ++i) {
    const Eigen::Vector3f& n = wn[3 * i];
    CHECK(std::abs(n.norm() - 1.f) < 1e-5f);
    const Eigen::Vector3f fd = (wp[3 * i + 1] - wp[3 * i]).cross(wp[3 * i + 2] - wp[3 * i]).normalized();
    const double deg = std::acos(std::clamp<double>(fd.dot(n), -1, 1)) * 180 / M_PI;
    worst_deg = std::max(worst_deg, deg);
    mean_deg += deg / m;
    worst_pos = std::max<double>(worst_pos, (wp[3 * i] - bend(probe[3 * i])).norm());
  }
  INFO("normal angle to finite differences: mean " << mean_deg << " deg, worst " << worst_deg << " deg; position "
                                                   << worst_pos * 1e3 << " mm from the exact bend");
  CHECK(worst_deg < 1.0);
  CHECK(mean_deg < 0.3);
  CHECK(worst_pos < 1e-4);  // 0.1 mm
}

TEST_CASE("adding nodes where the template grows restores coverage", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto a = test::SheetPoints(8000, 0.04f, 0.04f, 6);
  auto g = DeformationGraph::Build(ctx, a).value();
  const int before = g.num_nodes();
  auto grown = test::SheetPoints(16000, 0.08f, 0.04f, 7);  // twice as wide
  auto s0 = g.ComputeSkinning(grown).value();
  CHECK(s0.num_unbound > 0);  // far points have no node in reach and would not move
  auto added = g.AddNodesForUncoveredPoints(grown);
  REQUIRE(added.ok());
  CHECK(*added > 0);
  CHECK(g.num_nodes() == before + *added);
  auto s1 = g.ComputeSkinning(grown).value();
  CHECK(s1.num_unbound == 0);
  CHECK(*g.AddNodesForUncoveredPoints(grown) == 0);  // idempotent
  CHECK(*g.AddNodesForUncoveredPoints(a) == 0);
}

namespace {
// Skinning rows of a buffer as host vectors (ids, weights).
std::pair<std::vector<std::int32_t>, std::vector<float>> Rows(const Skinning& s) {
  return {s.node_index.ToHost().value(), s.weight.ToHost().value()};
}
}  // namespace

TEST_CASE("updating a skinning after the graph grew equals recomputing it", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto a = test::SheetPoints(8000, 0.04f, 0.04f, 6);
  auto g = DeformationGraph::Build(ctx, a).value();
  const auto grown = test::SheetPoints(16000, 0.08f, 0.04f, 7);
  auto pts = UploadPoints(ctx, grown).value();
  auto cached = g.ComputeSkinning(pts).value();
  const std::size_t unbound_before = cached.num_unbound;
  REQUIRE(unbound_before > 0);
  const int added = g.AddNodesForUncoveredPoints(grown).value();
  REQUIRE(added > 0);
  CHECK(cached.graph_id == g.id());  // growing keeps the node set's identity
  auto n = g.UpdateSkinning(pts, cached);
  REQUIRE(n.ok());
  INFO(*n << " of " << grown.size() << " points recomputed for " << added << " new nodes");
  CHECK(*n > 0);
  CHECK(*n < grown.size());  // only the points near the new nodes
  const auto full = g.ComputeSkinning(pts).value();
  CHECK(cached.num_nodes == full.num_nodes);
  CHECK(cached.num_unbound == full.num_unbound);
  const auto [ids_u, w_u] = Rows(cached);
  const auto [ids_f, w_f] = Rows(full);
  CHECK(ids_u == ids_f);
  CHECK(w_u == w_f);
  // Up to date already: nothing to do.
  CHECK(*g.UpdateSkinning(pts, cached) == 0);
  // A skinning of another graph is recomputed in full; a wrong point count is an error.
  auto other = DeformationGraph::Build(ctx, grown).value();
  CHECK(other.id() != g.id());
  auto r = other.UpdateSkinning(pts, cached);
  REQUIRE(r.ok());
  CHECK(*r == grown.size());
  CHECK(cached.graph_id == other.id());
  auto fewer = UploadPoints(ctx, std::vector<Eigen::Vector3f>(grown.begin(), grown.begin() + 100)).value();
  auto bad = other.UpdateSkinning(fewer, cached);
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().code() == StatusCode::kInvalidArgument);
  CHECK(bad.status().message().find("16000 points") != std::string::npos);
}

TEST_CASE("sampling is deterministic for a seed", "[graph]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(6000, 0.06f, 0.04f, 8);
  DeformationGraphOptions o;
  o.sampling = NodeSampling::kPoissonDisk;
  o.seed = 42;
  auto g1 = DeformationGraph::Build(ctx, pts, o).value();
  auto g2 = DeformationGraph::Build(test::CpuContext(), pts, o).value();
  CHECK(g1.nodes() == g2.nodes());
  o.seed = 43;
  auto g3 = DeformationGraph::Build(ctx, pts, o).value();
  CHECK(g1.nodes() != g3.nodes());
}

TEST_CASE("bad input to the graph is a typed error", "[graph][errors]") {
  const Context ctx = test::CpuContext();
  const auto pts = test::SheetPoints(2000, 0.04f, 0.04f, 9);
  CHECK(DeformationGraph::Build(ctx, {}).status().code() == StatusCode::kInvalidArgument);
  auto nan = pts;
  nan[17].y() = std::nanf("");
  auto r = DeformationGraph::Build(ctx, nan);
  REQUIRE_FALSE(r.ok());
  CHECK(r.status().message().find("point 17") != std::string::npos);
  for (double spacing : {0.0, -0.01, static_cast<double>(NAN)}) {
    DeformationGraphOptions o;
    o.node_spacing = spacing;
    auto e = DeformationGraph::Build(ctx, pts, o);
    REQUIRE_FALSE(e.ok());
    CHECK(e.status().message().find("node_spacing") != std::string::npos);
  }
  DeformationGraphOptions k0;
  k0.nodes_per_point = 0;
  CHECK(DeformationGraph::Build(ctx, pts, k0).status().message().find("nodes_per_point") != std::string::npos);
  k0.nodes_per_point = 17;
  CHECK_FALSE(DeformationGraph::Build(ctx, pts, k0).ok());
  // More nodes per point than nodes: a tiny cloud at a coarse spacing.
  DeformationGraphOptions coarse;
  coarse.node_spacing = 0.05;
  auto few = DeformationGraph::Build(ctx, pts, coarse);
  REQUIRE_FALSE(few.ok());
  CHECK(few.status().message().find("fewer than") != std::string::npos);
  DeformationGraphOptions cov;
  cov.coverage_radius = 0.02;  // larger than the 15 mm support
  CHECK_FALSE(cov.Validate().ok());
  // Skinning and warps reject bad inputs too.
  auto g = DeformationGraph::Build(ctx, pts).value();
  auto sk = g.ComputeSkinning(nan);
  REQUIRE_FALSE(sk.ok());
  CHECK(sk.status().message().find("point 17") != std::string::npos);
  auto s = g.ComputeSkinning(pts).value();
  auto pb = UploadPoints(ctx, pts).value();
  auto wrong = UploadPoints(ctx, std::vector<Eigen::Vector3f>(3)).value();
  Buffer<Float3> out;
  CHECK(WarpPoints(s, pb, wrong, out).message().find("node_displacements") != std::string::npos);
  auto disp = UploadPoints(ctx, std::vector<Eigen::Vector3f>(g.num_nodes(), Eigen::Vector3f::Zero())).value();
  CHECK(WarpPoints(s, wrong, disp, out).message().find("points") != std::string::npos);
  CHECK_FALSE(WarpPoints(Skinning{}, pb, disp, out).ok());
  CHECK_FALSE(DeformationGraph::Build(Context(), pts).ok());
}
