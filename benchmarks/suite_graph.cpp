// Suites "graph" (build + skinning of a 300k-point template) and "warp" (1M points, 8 nodes
// each, data resident in the backend's memory; a plain copy of the same bytes as reference).
#include <cmath>
#include <random>

#include "bench.hpp"

namespace nrslam::bench {
namespace {

// A 640 x 480 depth map's worth of points on an 80 x 60 mm bumpy sheet at ~80 mm (tissue-like).
std::vector<Eigen::Vector3f> TemplatePoints(std::size_t n, float wx, float wy, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<float> ux(0.f, wx), uy(0.f, wy);
  std::vector<Eigen::Vector3f> pts(n);
  for (auto& p : pts) {
    const float x = ux(rng), y = uy(rng);
    p = {x, y, 0.08f + 0.004f * std::sin(x / 0.012f) * std::cos(y / 0.012f)};
  }
  return pts;
}

void RunGraph(const SuiteEnv& env, Reporter& rep) {
  const std::size_t n = env.quick ? 100000 : 300000;
  const auto pts = TemplatePoints(n, 0.08f, 0.06f, 1);
  const int repeats = env.quick ? 3 : 9;
  for (const Context& ctx : env.contexts) {
    DeformationGraphOptions o;  // 5 mm spacing, voxel grid, k = 8
    auto cloud = Check(UploadPoints(ctx, pts), "upload");
    int nodes = 0;
    std::size_t edges = 0;
    std::vector<double> build_ms, skin_ms;
    auto samples = TimeRepeated(ctx, 1, repeats, [&] {
      const auto t0 = std::chrono::steady_clock::now();
      auto g = Check(DeformationGraph::Build(ctx, pts, o), "build");
      const auto t1 = std::chrono::steady_clock::now();
      auto s = Check(g.ComputeSkinning(cloud), "skinning");
      Check(ctx.Synchronize(), "sync");
      const auto t2 = std::chrono::steady_clock::now();
      build_ms.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
      skin_ms.push_back(std::chrono::duration<double, std::milli>(t2 - t1).count());
      nodes = g.num_nodes();
      edges = g.edges().size();
    });
    auto median = [](std::vector<double> v) {
      std::sort(v.begin(), v.end());
      return v[v.size() / 2];
    };
    Record r;
    r.suite = "graph";
    r.case_name = env.quick ? "points100k_5mm" : "points300k_5mm";
    r.backend = std::string(ToString(ctx.backend()));
    r.device = ctx.device_name();
    r.items = static_cast<double>(n);
    r.samples_ms = samples;
    r.Metric("nodes", static_cast<double>(nodes));
    r.Metric("edges", static_cast<double>(edges));
    // Node sampling and edge linking are host code on every backend; the weights run on r.backend.
    r.Metric("sampling_edges_ms", median(build_ms));
    r.Metric("sampling_edges_backend", std::string("cpu"));
    r.Metric("weights_ms", median(skin_ms));
    r.Metric("weights_backend", r.backend);
    rep.Add(std::move(r));
  }
}

void RunWarp(const SuiteEnv& env, Reporter& rep) {
  const std::size_t n = env.quick ? 200000 : 1000000;
  const auto pts = TemplatePoints(n, 0.08f, 0.06f, 2);
  const int repeats = env.quick ? 5 : 21;
  for (const Context& ctx : env.contexts) {
    auto g = Check(DeformationGraph::Build(ctx, pts), "build");
    auto cloud = Check(UploadPoints(ctx, pts), "upload");
    auto skin = Check(g.ComputeSkinning(cloud), "skinning");
    std::mt19937 rng(7);
    std::normal_distribution<float> d(0, 0.002f);
    std::vector<Eigen::Vector3f> disp(g.num_nodes());
    for (auto& v : disp) v = {d(rng), d(rng), d(rng)};
    auto dbuf = Check(UploadPoints(ctx, disp), "upload");
    auto out = Check(Buffer<Float3>::Create(ctx, n), "alloc");
    const std::string tag = std::to_string(n / 1000) + (n >= 1000000 ? "" : "k");
    const std::string base = n >= 1000000 ? "points1M_k8" : "points" + std::to_string(n / 1000) + "k_k8";

    // Bytes the warp moves: points in + 8 indices + 8 weights in + points out (node table is cached).
    const double bytes = static_cast<double>(n) * (12 + 32 + 32 + 12);
    auto warp = TimeRepeated(ctx, 3, repeats, [&] { Check(WarpPoints(skin, cloud, dbuf, out), "warp"); });

    // Reference: a plain copy within the backend moving the same bytes (half read, half written).
    const std::size_t copy_bytes = static_cast<std::size_t>(bytes / 2);
    auto src = Check(Buffer<std::uint8_t>::Create(ctx, copy_bytes), "alloc");
    auto dst = Check(Buffer<std::uint8_t>::Create(ctx, copy_bytes), "alloc");
    auto copy = TimeRepeated(ctx, 3, repeats, [&] {
      Check(detail::CopyWithinBackend(ctx, dst.data(), src.data(), copy_bytes), "copy");
    });

    Record rc;
    rc.suite = "warp";
    rc.case_name = "copy_same_bytes";
    rc.backend = std::string(ToString(ctx.backend()));
    rc.device = ctx.device_name();
    rc.items = static_cast<double>(n);
    rc.samples_ms = copy;
    rc.Metric("bytes_moved", bytes);
    rc.Metric("gb_per_s", bytes / (rc.median_ms() * 1e-3) / 1e9);
    rc.Metric("copy_kind", std::string(ctx.is_cuda() ? "cudaMemcpyAsync device-to-device" : "memcpy, one thread"));

    Record rw;
    rw.suite = "warp";
    rw.case_name = base;
    rw.backend = rc.backend;
    rw.device = rc.device;
    rw.items = static_cast<double>(n);
    rw.samples_ms = warp;
    rw.Metric("nodes", static_cast<double>(g.num_nodes()));
    rw.Metric("bytes_moved", bytes);
    rw.Metric("gb_per_s", bytes / (rw.median_ms() * 1e-3) / 1e9);
    rw.Metric("fraction_of_copy_bandwidth", rc.median_ms() / rw.median_ms());
    rw.Metric("data_resident", true);

    // Dual-quaternion blend of points and normals.
    std::vector<DualQuaternion> dq(g.num_nodes());
    for (auto& q : dq) {
      const Eigen::Vector3f axis(d(rng), d(rng), d(rng));
      q = MakeDualQuaternion(Eigen::Quaternionf(Eigen::AngleAxisf(10 * axis.norm(), axis.normalized())),
                             Eigen::Vector3f(d(rng), d(rng), d(rng)));
    }
    auto qbuf = Check(Buffer<DualQuaternion>::FromHost(ctx, dq), "upload");
    auto normals = Check(UploadPoints(ctx, std::vector<Eigen::Vector3f>(n, Eigen::Vector3f::UnitZ())), "upload");
    auto on = Check(Buffer<Float3>::Create(ctx, n), "alloc");
    auto dqt = TimeRepeated(ctx, 2, repeats, [&] {
      Check(WarpPointsAndNormals(skin, cloud, normals, qbuf, out, on), "dq warp");
    });
    Record rq;
    rq.suite = "warp";
    rq.case_name = base + "_dq_normals";
    rq.backend = rc.backend;
    rq.device = rc.device;
    rq.items = static_cast<double>(n);
    rq.samples_ms = dqt;
    const double qbytes = static_cast<double>(n) * (24 + 64 + 24);
    rq.Metric("bytes_moved", qbytes);
    rq.Metric("gb_per_s", qbytes / (rq.median_ms() * 1e-3) / 1e9);
    rep.Add(std::move(rw));
    rep.Add(std::move(rq));
    rep.Add(std::move(rc));
    (void)tag;
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("graph", "deformation graph: node sampling, edges and skinning of a 300k-point template", RunGraph);
NRSLAM_BENCH_SUITE("warp", "warp 1M points by 8 nodes each (displacements; dual quaternions with normals)", RunWarp);

}  // namespace nrslam::bench
