// The row-wise CPU passes of the template map (src/backends/cpu/mosaic_cpu.cpp; baseline instruction
// set and the best this CPU has) against the element functions run pixel by pixel
// (NRSLAM_MOSAIC_CPU_REFERENCE=1): bit-identical point arrays, colour
// weights and renders after a sequence of Integrate calls, multi-band and linear, rigid and through
// a deformation graph, on an image smaller than the widest blur (border paths only) and with holes
// and non-finite values in the depth.
#include <catch2/catch.hpp>

#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <optional>
#include <random>
#include <string>

#include "mosaic/mosaic_test_util.hpp"
#include "nrslam/deformation/deformation_graph.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using namespace nrslam::test::mosaic;

namespace {

// The CPU paths: the element functions pixel by pixel, the row kernels on the baseline
// instruction set, and on the best one this CPU has (AVX2 where present).
enum class Path { kReference, kGeneric, kBest };

struct Snapshot {
  std::vector<Float3> canon, normal, band[3];
  std::vector<float> cweight, tweight;
  TemplateRender render;
  std::size_t added_last = 0, merged_last = 0, color_updated_last = 0;
};

template <typename T>
bool SameBits(const std::vector<T>& a, const std::vector<T>& b) {
  return a.size() == b.size() && (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(T)) == 0);
}
bool SameBits(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() &&
         std::memcmp(a.data, b.data, a.total() * a.elemSize()) == 0;
}

struct Input {
  std::vector<GtFrame> frames;
  CameraIntrinsics K;
  const DeformationGraph* graph = nullptr;
  std::vector<Buffer<Float3>> disp;  // per frame, with graph
};

Snapshot Run(Path path, const Input& in, const TemplateMapOptions& o) {
  test::ScopedEnv ref("NRSLAM_MOSAIC_CPU_REFERENCE", path == Path::kReference ? "1" : nullptr);
  test::ScopedEnv isa("NRSLAM_MOSAIC_CPU_ISA", path == Path::kGeneric ? "generic" : nullptr);
  auto m = TemplateMap::Create(test::CpuContext(), o);
  REQUIRE(m.ok());
  for (std::size_t f = 0; f < in.frames.size(); ++f) {
    const auto& fr = in.frames[f];
    const Status s = in.graph ? m->Integrate(fr.color, fr.depth, in.K, fr.T_wc, in.graph, &in.disp[f])
                              : m->Integrate(fr.color, fr.depth, in.K, fr.T_wc);
    INFO(s.ToString());
    REQUIRE(s.ok());
  }
  Snapshot r;
  r.canon = m->canonical_positions().ToHost().value();
  r.normal = m->canonical_normals().ToHost().value();
  for (int k = 0; k < 3; ++k) r.band[k] = m->color_band(k).ToHost().value();
  const PointCloud pc = m->ToPointCloud().value();
  r.cweight = pc.scalars.at("color_weight");
  r.tweight = pc.scalars.at("tsdf_weight");
  auto rend = in.graph ? m->Render(in.K, in.frames.back().T_wc, in.graph, &in.disp.back())
                       : m->Render(in.K, in.frames.back().T_wc);
  REQUIRE(rend.ok());
  r.render = std::move(rend).value();
  r.added_last = m->last_stats().points_added;
  r.merged_last = m->last_stats().merged;
  r.color_updated_last = m->last_stats().color_updated;
  return r;
}

void RequireSame(const Input& in, const TemplateMapOptions& o) {
  const Snapshot ref = Run(Path::kReference, in, o);
  for (Path path : {Path::kGeneric, Path::kBest}) {
    INFO((path == Path::kGeneric ? "generic" : "best") << " instruction set");
    const Snapshot fast = Run(path, in, o);
    INFO("points " << ref.canon.size() << " / " << fast.canon.size());
    REQUIRE(ref.canon.size() > 0);
    CHECK(SameBits(ref.canon, fast.canon));
    CHECK(SameBits(ref.normal, fast.normal));
    for (int k = 0; k < 3; ++k) CHECK(SameBits(ref.band[k], fast.band[k]));
    CHECK(SameBits(ref.cweight, fast.cweight));
    CHECK(SameBits(ref.tweight, fast.tweight));
    CHECK(SameBits(ref.render.color_bgr8, fast.render.color_bgr8));
    CHECK(SameBits(ref.render.depth_m, fast.render.depth_m));
    CHECK(SameBits(ref.render.point_index, fast.render.point_index));
    CHECK(ref.added_last == fast.added_last);
    CHECK(ref.merged_last == fast.merged_last);
    CHECK(ref.color_updated_last == fast.color_updated_last);
  }
}

sim::TissueScene MakeScene(bool breathing) {
  auto s = sim::TissueScene::Create(test::CpuContext(), SmallScene(breathing));
  REQUIRE(s.ok());
  return std::move(s).value();
}

// Holes, NaN, inf and out-of-range depths at random pixels (seeded).
void Damage(GtFrame& f, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_int_distribution<int> ux(0, f.depth.cols - 1), uy(0, f.depth.rows - 1), kind(0, 3);
  const int n = f.depth.cols * f.depth.rows / 50;
  for (int i = 0; i < n; ++i) {
    float& d = f.depth.at<float>(uy(rng), ux(rng));
    switch (kind(rng)) {
      case 0: d = 0; break;
      case 1: d = std::numeric_limits<float>::quiet_NaN(); break;
      case 2: d = std::numeric_limits<float>::infinity(); break;
      default: d = 5.f; break;  // beyond max_depth_m
    }
  }
}

}  // namespace

TEST_CASE("mosaic cpu: row-wise passes are bit-identical to the element functions, through a graph",
          "[mosaic]") {
  auto scene = MakeScene(true);
  Input in;
  in.frames = RenderFrames(scene, {0, 6, 12, 18, 24});
  Damage(in.frames[2], 7);
  in.K = scene.rig().left;
  const PointCloud surf = scene.CanonicalSurface();
  std::vector<Eigen::Vector3f> sub;
  for (std::size_t i = 0; i < surf.size(); i += 7) sub.push_back(surf.positions[i]);
  auto graph = DeformationGraph::Build(test::CpuContext(), sub, DeformationGraphOptions{});
  REQUIRE(graph.ok());
  in.graph = &*graph;
  for (const auto& f : in.frames) {
    std::vector<Eigen::Vector3f> d(graph->num_nodes());
    for (int i = 0; i < graph->num_nodes(); ++i) {
      const Eigen::Vector3d x = graph->nodes()[i].cast<double>();
      d[i] = (scene.DeformedPosition(x, f.t) - x).cast<float>();
    }
    in.disp.push_back(UploadPoints(test::CpuContext(), d).value());
  }
  TemplateMapOptions o;
  o.initial_capacity = 1 << 12;  // reallocations on the way
  RequireSame(in, o);
}

TEST_CASE("mosaic cpu: row-wise passes are bit-identical to the element functions, rigid, both blendings",
          "[mosaic]") {
  auto scene = MakeScene(false);
  Input in;
  in.frames = RenderFrames(scene, {0, 4, 8, 12});
  Damage(in.frames[1], 3);
  in.K = scene.rig().left;
  for (ColorBlending b : {ColorBlending::kMultiBand, ColorBlending::kLinear}) {
    for (bool border : {true, false}) {
      INFO(ToString(b) << " border_confidence " << border);
      TemplateMapOptions o;
      o.blending = b;
      o.border_confidence = border;
      o.band_sigmas_px = {1.0, 2.5, 7.0};
      RequireSame(in, o);
    }
  }
}

TEST_CASE("mosaic cpu: bit-identical on an image narrower and lower than the widest blur", "[mosaic]") {
  // 29 x 17 crops: the sigma-6 blur (radius 18) has no interior row or column, the sigma-3 blur
  // (radius 9) an interior of a few columns only.
  auto scene = MakeScene(false);
  Input in;
  const auto full = RenderFrames(scene, {0, 3, 6});
  const int x0 = 140, y0 = 100, w = 29, h = 17;
  for (const auto& f : full) {
    GtFrame c = f;
    c.color = f.color(cv::Rect(x0, y0, w, h)).clone();
    c.depth = f.depth(cv::Rect(x0, y0, w, h)).clone();
    in.frames.push_back(c);
  }
  Damage(in.frames[1], 11);
  in.K = scene.rig().left;
  in.K.width = w;
  in.K.height = h;
  in.K.cx -= x0;
  in.K.cy -= y0;
  RequireSame(in, TemplateMapOptions{});
}
