// CPU vs CUDA equivalence of the template map. The same frames go into a CPU and a CUDA map; the
// kernels are the same element functions, but the device may contract multiply-adds (FMA) and
// z-buffer ties can then resolve differently, so counts and images agree within small tolerances
// rather than bit for bit. The CUDA map's surface must pass the same ground-truth checks as the CPU's.
#include <catch2/catch.hpp>

#include "mosaic/mosaic_test_util.hpp"
#include "nrslam/deformation/deformation_graph.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using namespace nrslam::test::mosaic;

namespace {

// |a - b| within `rel` of the larger, or within `abs_tol` (small counts differ by a few ties).
bool Close(double a, double b, double rel, double abs_tol = 20) {
  return std::abs(a - b) <= std::max(abs_tol, rel * std::max(std::abs(a), std::abs(b)));
}

// Fraction of pixels covered by either render whose colours differ by more than 2 levels in any
// channel, or where only one render has a point.
double ImageMismatch(const TemplateRender& a, const TemplateRender& b) {
  const cv::Mat any = (a.depth_m > 0) | (b.depth_m > 0);
  cv::Mat diff;
  cv::absdiff(a.color_bgr8, b.color_bgr8, diff);
  std::vector<cv::Mat> ch;
  cv::split(diff, ch);
  const cv::Mat off = ((cv::max(cv::max(ch[0], ch[1]), ch[2]) > 2) | ((a.depth_m > 0) != (b.depth_m > 0))) & any;
  return static_cast<double>(cv::countNonZero(off)) / std::max(1, cv::countNonZero(any));
}

}  // namespace

TEST_CASE("mosaic cuda matches cpu on a static scan (multi-band and linear)", "[cuda][mosaic]") {
  auto scene = sim::TissueScene::Create(test::CpuContext(), SmallScene(false)).value();
  std::vector<int> idx;
  for (int i = 0; i < 24; i += 2) idx.push_back(i);
  const auto frames = RenderFrames(scene, idx);
  const CameraIntrinsics K = scene.rig().left;
  for (ColorBlending b : {ColorBlending::kMultiBand, ColorBlending::kLinear}) {
    INFO(ToString(b));
    TemplateMapOptions o;
    o.blending = b;
    o.initial_capacity = 1 << 14;
    auto cpu = TemplateMap::Create(test::CpuContext(), o).value();
    auto gpu = TemplateMap::Create(test::CudaContext(), o).value();
    for (const auto& f : frames) {
      REQUIRE(cpu.Integrate(f.color, f.depth, K, f.T_wc).ok());
      REQUIRE(gpu.Integrate(f.color, f.depth, K, f.T_wc).ok());
      const auto& sc = cpu.last_stats();
      const auto& sg = gpu.last_stats();
      CHECK(Close(sc.points_added, sg.points_added, 0.01));
      CHECK(Close(sc.merged, sg.merged, 0.01));
      CHECK(Close(sc.projected, sg.projected, 0.01));
    }
    CHECK(gpu.canonical_positions().memory() == MemoryKind::kCuda);
    CHECK(Close(cpu.size(), gpu.size(), 0.01));
    const auto pg = gpu.ToPointCloud().value();
    REQUIRE(pg.Validate().ok());
    const Consistency c = CheckSurface(pg, scene, frames.back(), K, 0.5e-3);
    CHECK(c.median_err < 5e-5);
    CHECK(c.frac_off < 0.002);
    CHECK(c.points_per_pixel < 1.6);
    const auto rc = cpu.Render(K, frames[frames.size() / 2].T_wc).value();
    const auto rg = gpu.Render(K, frames[frames.size() / 2].T_wc).value();
    CHECK(ImageMismatch(rc, rg) < 0.01);
    const Sharpness shc = MeasureSharpness(cpu, frames[frames.size() / 2], K);
    const Sharpness shg = MeasureSharpness(gpu, frames[frames.size() / 2], K);
    CHECK(Close(shc.mosaic, shg.mosaic, 0.02));
  }
}

TEST_CASE("mosaic cuda: identical frames keep colours; deformation through a device graph", "[cuda][mosaic]") {
  auto scene = sim::TissueScene::Create(test::CpuContext(), SmallScene(true)).value();
  std::vector<int> idx;
  for (int i = 0; i <= 60; i += 12) idx.push_back(i);
  const auto frames = RenderFrames(scene, idx);
  const CameraIntrinsics K = scene.rig().left;
  const Context gctx = test::CudaContext();
  {
    auto gpu = TemplateMap::Create(gctx, {}).value();
    REQUIRE(gpu.Integrate(frames[0].color, frames[0].depth, K, frames[0].T_wc).ok());
    const auto a = gpu.ToPointCloud().value();
    REQUIRE(gpu.Integrate(frames[0].color, frames[0].depth, K, frames[0].T_wc).ok());
    CHECK(gpu.last_stats().points_added == 0);
    const auto b = gpu.ToPointCloud().value();
    REQUIRE(a.size() == b.size());
    for (std::size_t i = 0; i < a.size(); ++i) {
      REQUIRE(a.colors[i].r == b.colors[i].r);
      REQUIRE(a.colors[i].g == b.colors[i].g);
      REQUIRE(a.colors[i].b == b.colors[i].b);
    }
  }
  const PointCloud surf = scene.CanonicalSurface();
  std::vector<Eigen::Vector3f> sub;
  for (std::size_t i = 0; i < surf.size(); i += 7) sub.push_back(surf.positions[i]);
  auto graph = DeformationGraph::Build(gctx, sub, {});
  REQUIRE(graph.ok());
  auto cgraph = DeformationGraph::Build(test::CpuContext(), sub, {});
  REQUIRE(cgraph.ok());
  auto gpu = TemplateMap::Create(gctx, {}).value();
  auto cpu = TemplateMap::Create(test::CpuContext(), {}).value();
  for (const auto& f : frames) {
    std::vector<Eigen::Vector3f> d(graph->num_nodes());
    for (int i = 0; i < graph->num_nodes(); ++i) {
      const Eigen::Vector3d x = graph->nodes()[i].cast<double>();
      d[i] = (scene.DeformedPosition(x, f.t) - x).cast<float>();
    }
    auto dg = UploadPoints(gctx, d).value();
    auto dc = UploadPoints(test::CpuContext(), d).value();
    REQUIRE(gpu.Integrate(f.color, f.depth, K, f.T_wc, &*graph, &dg).ok());
    REQUIRE(cpu.Integrate(f.color, f.depth, K, f.T_wc, &*cgraph, &dc).ok());
  }
  CHECK(Close(cpu.size(), gpu.size(), 0.01));
  const Consistency c = CheckSurface(gpu.ToPointCloud().value(), scene, frames.back(), K, 0.5e-3);
  CHECK(c.median_err < 1e-4);
  CHECK(c.frac_off < 0.01);
  // A CPU graph with a CUDA map is a typed error.
  std::vector<Eigen::Vector3f> d(cgraph->num_nodes());
  auto dc = UploadPoints(test::CpuContext(), d).value();
  CHECK(gpu.Integrate(frames[0].color, frames[0].depth, K, frames[0].T_wc, &*cgraph, &dc).code() ==
        StatusCode::kInvalidArgument);
}
