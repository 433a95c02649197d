// CPU vs CUDA equivalence of the deformation graph (the CPU backend is the oracle).
// Tolerances: node indices identical for >= 99.9 % of the slots (float rounding may reorder
// near-equal distances: nvcc contracts to FMA, the host compiler does not); weights within 1e-5;
// warped positions within 1e-6 m; dual-quaternion warps within 2e-6 m, normals within 1e-5.
#include <catch2/catch.hpp>
#include <limits>
#include <random>
#include <sstream>

#include "nrslam/nrslam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {
std::vector<Eigen::Vector3f> RandomDisplacements(int n, float scale, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> d(0, scale);
  std::vector<Eigen::Vector3f> v(n);
  for (auto& x : v) x = {d(rng), d(rng), d(rng)};
  return v;
}
}  // namespace

TEST_CASE("CUDA context and buffers live on the device", "[cuda][buffer]") {
  const Context gpu = test::CudaContext();
  CHECK(gpu.backend() == BackendKind::kCuda);
  std::vector<float> v(1000);
  for (int i = 0; i < 1000; ++i) v[i] = 0.5f * i;
  auto b = Buffer<float>::FromHost(gpu, v).value();
  CHECK(b.memory() == MemoryKind::kCuda);
  REQUIRE(b.Resize(5000).ok());
  auto h = b.ToHost().value();
  CHECK(std::vector<float>(h.begin(), h.begin() + 1000) == v);
}

TEST_CASE("CUDA skinning and warps match the CPU backend", "[cuda][graph][warp]") {
  const Context cpu = test::CpuContext();
  const Context gpu = test::CudaContext();
  std::vector<Eigen::Vector3f> normals;
  const auto pts = test::SheetPoints(200000, 0.12f, 0.09f, 11, &normals);
  for (bool continuous : {true, false}) {
    DYNAMIC_SECTION("continuous weights " << continuous) {
      DeformationGraphOptions o;
      o.continuous_weights = continuous;
      auto gc = DeformationGraph::Build(cpu, pts, o).value();
      auto gg = DeformationGraph::Build(gpu, pts, o).value();
      REQUIRE(gc.nodes() == gg.nodes());  // sampling is host code, identical
      REQUIRE(gg.device_nodes().memory() == MemoryKind::kCuda);
      auto sc = gc.ComputeSkinning(pts).value();
      auto sg = gg.ComputeSkinning(pts).value();
      CHECK(sc.num_unbound == sg.num_unbound);
      const auto ic = sc.node_index.ToHost().value(), ig = sg.node_index.ToHost().value();
      const auto wc = sc.weight.ToHost().value(), wg = sg.weight.ToHost().value();
      std::size_t same = 0;
      float wdiff = 0;
      for (std::size_t i = 0; i < ic.size(); ++i) {
        same += ic[i] == ig[i];
        if (ic[i] == ig[i]) wdiff = std::max(wdiff, std::abs(wc[i] - wg[i]));
      }
      CHECK(static_cast<double>(same) / ic.size() >= 0.999);
      CHECK(wdiff < 1e-5f);

      const auto disp = RandomDisplacements(gc.num_nodes(), 0.002f, 5);
      auto pc = UploadPoints(cpu, pts).value();
      auto pg = UploadPoints(gpu, pts).value();
      Buffer<Float3> oc, og;
      REQUIRE(WarpPoints(sc, pc, UploadPoints(cpu, disp).value(), oc).ok());
      REQUIRE(WarpPoints(sg, pg, UploadPoints(gpu, disp).value(), og).ok());
      CHECK(og.memory() == MemoryKind::kCuda);
      const auto hc = DownloadPoints(oc).value(), hg = DownloadPoints(og).value();
      float perr = 0;
      for (std::size_t i = 0; i < hc.size(); ++i) perr = std::max(perr, (hc[i] - hg[i]).norm());
      CHECK(perr < 1e-6f);

      // Per-node rigid transforms, random small rotations + translations.
      std::mt19937 rng(3);
      std::normal_distribution<float> n(0, 0.05f);
      std::vector<DualQuaternion> dq;
      for (int i = 0; i < gc.num_nodes(); ++i) {
        const Eigen::Vector3f axis = Eigen::Vector3f(n(rng), n(rng), n(rng));
        dq.push_back(MakeDualQuaternion(Eigen::Quaternionf(Eigen::AngleAxisf(axis.norm(), axis.normalized())),
                                        Eigen::Vector3f(n(rng), n(rng), n(rng)) * 0.02f));
      }
      Buffer<Float3> opc, onc, opg, ong;
      REQUIRE(WarpPointsAndNormals(sc, pc, UploadPoints(cpu, normals).value(), Buffer<DualQuaternion>::FromHost(cpu, dq).value(),
                                   opc, onc).ok());
      REQUIRE(WarpPointsAndNormals(sg, pg, UploadPoints(gpu, normals).value(), Buffer<DualQuaternion>::FromHost(gpu, dq).value(),
                                   opg, ong).ok());
      const auto a = DownloadPoints(opc).value(), b = DownloadPoints(opg).value();
      const auto an = DownloadPoints(onc).value(), bn = DownloadPoints(ong).value();
      REQUIRE(a.size() == pts.size());
      REQUIRE(b.size() == pts.size());
      REQUIRE(an.size() == pts.size());
      REQUIRE(bn.size() == pts.size());
      {
        // The same warp with named input buffers (no temporaries alive only during the call).
        auto ng = UploadPoints(gpu, normals).value();
        auto tg = Buffer<DualQuaternion>::FromHost(gpu, dq).value();
        REQUIRE(ng.size() == pts.size());
        const auto back = DownloadPoints(ng).value();
        CHECK((back[0] - normals[0]).norm() == 0.0f);
        Buffer<Float3> p2, n2;
        REQUIRE(WarpPointsAndNormals(sg, pg, ng, tg, p2, n2).ok());
        const auto bn2 = DownloadPoints(n2).value();
        REQUIRE(bn2.size() == pts.size());
        float e = 0;
        for (std::size_t i = 0; i < bn2.size(); ++i) e = std::max(e, (bn2[i] - bn[i]).norm());
        INFO("named buffers: normal 0 " << bn2[0].transpose() << " vs " << bn[0].transpose() << ", cpu " << an[0].transpose());
        CHECK(e < 1e-6f);
      }
      float e1 = 0, e2 = 0;
      std::size_t counted = 0, worst = 0, bad_normals = 0;
      const int k = sc.k;
      for (std::size_t i = 0; i < a.size(); ++i) {
        bool same_nodes = true;
        for (int j = 0; j < k; ++j) same_nodes &= ic[i * k + j] == ig[i * k + j];
        if (!same_nodes) continue;
        ++counted;
        e1 = std::max(e1, (a[i] - b[i]).norm());
        const float en = (an[i] - bn[i]).norm();
        bad_normals += en >= 1e-5f || !std::isfinite(en);
        if (en > e2 || !std::isfinite(en)) {
          e2 = std::isfinite(en) ? en : std::numeric_limits<float>::infinity();
          worst = i;
        }
      }
      {
        std::ostringstream os;
        os << "worst normal at point " << worst << ": input " << normals[worst].transpose() << ", cpu "
           << an[worst].transpose() << ", cuda " << bn[worst].transpose() << ", position cpu " << a[worst].transpose()
           << ", cuda " << b[worst].transpose() << "; slots";
        for (int j = 0; j < k; ++j) os << " " << ic[worst * k + j] << ":" << wc[worst * k + j] << "/" << wg[worst * k + j];
        os << "; " << bad_normals << " normals differ by >= 1e-5";
        INFO(os.str());
        CHECK(e2 < 1e-5f);
      }
      CHECK(counted > a.size() * 99 / 100);
      CHECK(e1 < 2e-6f);
    }
  }
}

TEST_CASE("CUDA skinning reports non-finite points and unbound points like the CPU", "[cuda][graph][errors]") {
  const Context gpu = test::CudaContext();
  auto pts = test::SheetPoints(20000, 0.06f, 0.04f, 13);
  auto g = DeformationGraph::Build(gpu, pts).value();
  auto far = pts;
  for (int i = 0; i < 10; ++i) far.push_back({1.f + i, 1.f, 1.f});
  auto s = g.ComputeSkinning(far).value();
  CHECK(s.num_unbound == 10);
  far[12345].z() = std::numeric_limits<float>::infinity();
  far[20001].x() = std::nanf("");
  auto bad = g.ComputeSkinning(far);
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().message().find("point 12345") != std::string::npos);
  // Buffers from another backend are rejected.
  auto host_pts = UploadPoints(test::CpuContext(), pts).value();
  CHECK(g.ComputeSkinning(host_pts).status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("host skinning of a CUDA graph is the CPU backend's", "[cuda][graph]") {
  const auto pts = test::SheetPoints(20000, 0.08f, 0.06f, 12);
  auto gc = DeformationGraph::Build(test::CpuContext(), pts).value();
  auto gg = DeformationGraph::Build(test::CudaContext(), pts).value();
  std::vector<std::int32_t> ic, ig;
  std::vector<float> wc, wg;
  REQUIRE(gc.ComputeSkinningOnHost(pts, &ic, &wc).ok());
  REQUIRE(gg.ComputeSkinningOnHost(pts, &ig, &wg).ok());
  CHECK(ic == ig);
  CHECK(wc == wg);
  CHECK(ic == gc.ComputeSkinning(pts).value().node_index.ToHost().value());
}

TEST_CASE("CUDA skinning update after the graph grew equals recomputing it", "[cuda][graph][update]") {
  const Context gpu = test::CudaContext();
  const auto a = test::SheetPoints(8000, 0.04f, 0.04f, 6);
  auto g = DeformationGraph::Build(gpu, a).value();
  const auto grown = test::SheetPoints(16000, 0.08f, 0.04f, 7);
  auto pts = UploadPoints(gpu, grown).value();
  REQUIRE(pts.memory() == MemoryKind::kCuda);
  auto cached = g.ComputeSkinning(pts).value();
  REQUIRE(*g.AddNodesForUncoveredPoints(grown) > 0);
  auto n = g.UpdateSkinning(pts, cached);
  REQUIRE(n.ok());
  CHECK(*n > 0);
  CHECK(*n < grown.size());
  const auto full = g.ComputeSkinning(pts).value();
  CHECK(cached.num_unbound == full.num_unbound);
  CHECK(cached.node_index.ToHost().value() == full.node_index.ToHost().value());
  CHECK(cached.weight.ToHost().value() == full.weight.ToHost().value());
}
