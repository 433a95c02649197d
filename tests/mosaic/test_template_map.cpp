// Tests of the template map: planar-TSDF merging (one surface, points inserted once), multi-band and
// linear blending, deformation through a graph, rendering, PLY export, capacity and bad input.
#include <catch2/catch.hpp>

#include <cstdio>
#include <filesystem>
#include <opencv2/imgcodecs.hpp>

#include "mosaic/mosaic_test_util.hpp"
#include "nrslam/deformation/deformation_graph.hpp"
#include "nrslam/io/ply.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using namespace nrslam::test::mosaic;
using Catch::Detail::Approx;

namespace {

sim::TissueScene MakeScene(bool breathing, sim::Trajectory traj = sim::Trajectory::kScan) {
  auto o = SmallScene(breathing);
  o.trajectory = traj;
  auto s = sim::TissueScene::Create(test::CpuContext(), o);
  REQUIRE(s.ok());
  return std::move(s).value();
}

TemplateMap MakeMap(ColorBlending b = ColorBlending::kMultiBand) {
  TemplateMapOptions o;
  o.blending = b;
  o.initial_capacity = 1 << 14;
  auto m = TemplateMap::Create(test::CpuContext(), o);
  REQUIRE(m.ok());
  return std::move(m).value();
}

std::string TmpPath(const std::string& name) {
  return (std::filesystem::temp_directory_path() / ("nrslam_mosaic_" + name)).string();
}

}  // namespace

TEST_CASE("mosaic: options name the bad field", "[mosaic]") {
  TemplateMapOptions o;
  REQUIRE(o.Validate().ok());
  auto bad = [](auto mutate, const char* field) {
    TemplateMapOptions x;
    mutate(x);
    const Status s = x.Validate();
    INFO(s.ToString());
    CHECK(s.code() == StatusCode::kInvalidArgument);
    CHECK(s.message().find(field) != std::string::npos);
  };
  bad([](auto& x) { x.truncation_m = 0; }, "truncation_m");
  bad([](auto& x) { x.truncation_m = std::nan(""); }, "truncation_m");
  bad([](auto& x) { x.weight_cap = 0.5; }, "weight_cap");
  bad([](auto& x) { x.band_sigmas_px = {2, 1, 3}; }, "band_sigmas_px[1]");
  bad([](auto& x) { x.band_sigmas_px = {0, 1, 3}; }, "band_sigmas_px[0]");
  bad([](auto& x) { x.coverage_radius_px = 2; }, "coverage_radius_px");
  bad([](auto& x) { x.initial_capacity = 0; }, "initial_capacity");
  bad([](auto& x) { x.max_points = 0; }, "max_points");
  bad([](auto& x) { x.canonical_iterations = -1; }, "canonical_iterations");
  bad([](auto& x) { x.max_depth_m = 0.001; }, "max_depth_m");
  bad([](auto& x) { x.blending = static_cast<ColorBlending>(7); }, "blending");
  CHECK(TemplateMap::Create(test::CpuContext(), [] {
          TemplateMapOptions x;
          x.splat_scale = -1;
          return x;
        }()).status().code() == StatusCode::kInvalidArgument);
  CHECK(TemplateMap::Create(Context(), {}).status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("mosaic: bad input is a typed error and leaves the map unchanged", "[mosaic]") {
  auto scene = MakeScene(false);
  const auto f = RenderFrames(scene, {0})[0];
  const CameraIntrinsics K = scene.rig().left;
  auto map = MakeMap();
  REQUIRE(map.Integrate(f.color, f.depth, K, f.T_wc).ok());
  const std::size_t n = map.size();
  auto expect = [&](const Status& s, const char* what) {
    INFO(s.ToString());
    CHECK(s.code() == StatusCode::kInvalidArgument);
    CHECK(s.message().find(what) != std::string::npos);
    CHECK(map.size() == n);
  };
  cv::Mat grey;
  cv::cvtColor(f.color, grey, cv::COLOR_BGR2GRAY);
  expect(map.Integrate(grey, f.depth, K, f.T_wc), "CV_8UC3");
  cv::Mat d16;
  f.depth.convertTo(d16, CV_16U, 1000);
  expect(map.Integrate(f.color, d16, K, f.T_wc), "CV_32FC1");
  expect(map.Integrate(cv::Mat(), f.depth, K, f.T_wc), "empty");
  cv::Mat small;
  cv::resize(f.depth, small, {100, 80});
  expect(map.Integrate(f.color, small, K, f.T_wc), "depth image is 100x80");
  CameraIntrinsics badK = K;
  badK.fx = -1;
  expect(map.Integrate(f.color, f.depth, badK, f.T_wc), "intrinsics");
  const SE3 nanpose(Eigen::Quaterniond::Identity(), Eigen::Vector3d(std::nan(""), 0, 0));
  expect(map.Integrate(f.color, f.depth, K, nanpose), "not finite");
  // Graph / displacement mismatches.
  std::vector<Eigen::Vector3f> pts;
  for (int i = 0; i < 200; ++i) pts.emplace_back(0.001f * (i % 20), 0.001f * (i / 20), 0.05f);
  auto g = DeformationGraph::Build(test::CpuContext(), pts, {});
  REQUIRE(g.ok());
  expect(map.Integrate(f.color, f.depth, K, f.T_wc, &*g, nullptr), "without node_displacements");
  auto wrong = UploadPoints(test::CpuContext(), std::vector<Eigen::Vector3f>(g->num_nodes() + 1));
  REQUIRE(wrong.ok());
  expect(map.Integrate(f.color, f.depth, K, f.T_wc, &*g, &*wrong), "node_displacements has");
  expect(map.Integrate(f.color, f.depth, K, f.T_wc, nullptr, &*wrong), "without a graph");
  CHECK(map.Render(badK, f.T_wc).status().code() == StatusCode::kInvalidArgument);
  CHECK(map.Render(K, nanpose).status().code() == StatusCode::kInvalidArgument);
  CHECK(GradientEnergy(cv::Mat()).status().code() == StatusCode::kInvalidArgument);
  CHECK(GradientEnergy(f.depth).status().code() == StatusCode::kInvalidArgument);
  // Non-finite depth values are "no depth", not an error.
  cv::Mat dn = f.depth.clone();
  dn.at<float>(10, 10) = std::nanf("");
  dn.at<float>(11, 10) = -1.f;
  CHECK(map.Integrate(f.color, dn, K, f.T_wc).ok());
}

TEST_CASE("mosaic: the same frame twice adds no points and keeps positions and colours", "[mosaic]") {
  auto scene = MakeScene(false);
  const auto f = RenderFrames(scene, {0})[0];
  const CameraIntrinsics K = scene.rig().left;
  for (ColorBlending b : {ColorBlending::kMultiBand, ColorBlending::kLinear}) {
    INFO(ToString(b));
    auto map = MakeMap(b);
    REQUIRE(map.Integrate(f.color, f.depth, K, f.T_wc).ok());
    const std::size_t n = map.size();
    CHECK(n == static_cast<std::size_t>(cv::countNonZero(f.depth > 0)));
    auto a = map.ToPointCloud().value();
    // Colours equal the image at the point's pixel (bands sum to the colour).
    std::size_t colour_mismatch = 0;
    for (std::size_t i = 0; i < n; ++i) {
      const Eigen::Vector2d uv = K.Project(f.T_wc.inverse() * a.positions[i].cast<double>());
      const cv::Vec3b c = f.color.at<cv::Vec3b>(static_cast<int>(std::lround(uv.y())), static_cast<int>(std::lround(uv.x())));
      if (std::abs(c[2] - a.colors[i].r) > 0 || std::abs(c[1] - a.colors[i].g) > 0 || std::abs(c[0] - a.colors[i].b) > 0)
        ++colour_mismatch;
    }
    CHECK(colour_mismatch == 0);
    REQUIRE(map.Integrate(f.color, f.depth, K, f.T_wc).ok());
    CHECK(map.size() == n);
    CHECK(map.last_stats().points_added == 0);
    CHECK(map.last_stats().merged == n);
    auto c = map.ToPointCloud().value();
    double max_move = 0;
    int max_colour = 0;
    for (std::size_t i = 0; i < n; ++i) {
      max_move = std::max(max_move, static_cast<double>((a.positions[i] - c.positions[i]).norm()));
      max_colour = std::max({max_colour, std::abs(a.colors[i].r - c.colors[i].r), std::abs(a.colors[i].g - c.colors[i].g),
                             std::abs(a.colors[i].b - c.colors[i].b)});
    }
    CHECK(max_move < 1e-6);
    CHECK(max_colour == 0);
    // And a render from the same camera reproduces the image where the surface is.
    auto r = map.Render(K, f.T_wc).value();
    cv::Mat diff;
    cv::absdiff(r.color_bgr8, f.color, diff);
    const cv::Mat m = f.depth > 0;
    CHECK(cv::countNonZero(m & (r.depth_m <= 0)) == 0);  // no holes
    CHECK(cv::countNonZero(r.depth_m > 0) < 1.02 * cv::countNonZero(m));  // discs reach past the edge by < 1 px
    std::vector<cv::Mat> ch;
    cv::split(diff, ch);
    cv::Mat maxdiff = cv::max(cv::max(ch[0], ch[1]), ch[2]);
    const cv::Mat off = (maxdiff > 1) & m;
    std::vector<cv::Point> where;
    cv::findNonZero(off, where);
    for (std::size_t i = 0; i < std::min<std::size_t>(5, where.size()); ++i) UNSCOPED_INFO("off at " << where[i] << " by " << int(maxdiff.at<std::uint8_t>(where[i])));
    CHECK(where.size() == 0);
  }
}

TEST_CASE("mosaic: a static scene seen by a moving camera gives one surface, points inserted once", "[mosaic]") {
  auto scene = MakeScene(false);
  std::vector<int> idx;
  for (int i = 0; i < 40; i += 2) idx.push_back(i);
  const auto frames = RenderFrames(scene, idx);
  const CameraIntrinsics K = scene.rig().left;
  auto map = MakeMap();
  std::vector<std::size_t> sizes;
  for (const auto& f : frames) {
    REQUIRE(map.Integrate(f.color, f.depth, K, f.T_wc).ok());
    sizes.push_back(map.size());
  }
  const auto pc = map.ToPointCloud().value();
  REQUIRE(pc.Validate().ok());
  for (const GtFrame* f : {&frames.front(), &frames[frames.size() / 2], &frames.back()}) {
    const Consistency c = CheckSurface(pc, scene, *f, K, 0.5e-3);
    INFO("landed " << c.landed << " median " << c.median_err << " p99 " << c.p99_err << " off " << c.frac_off
                   << " per pixel " << c.points_per_pixel);
    std::printf("mosaic static scan: %zu points, landed %zu, median %.1f um, p99 %.1f um, off %.4f, %.2f per pixel\n",
                pc.size(), c.landed, c.median_err * 1e6, c.p99_err * 1e6, c.frac_off, c.points_per_pixel);
    CHECK(c.landed > 50000);
    CHECK(c.median_err < 5e-5);
    CHECK(c.p99_err < 3e-4);
    CHECK(c.frac_off < 0.002);          // no second layer beyond half a millimetre
    CHECK(c.points_per_pixel < 1.6);    // a doubled layer would give >= 2
  }
  // Growth is the new area only: the camera moves 0.8 mm (about 3.6 pixels) per step, so each
  // step adds at most a few border columns and rows, not a frame's worth of points.
  const std::size_t first = sizes.front();
  for (std::size_t i = 1; i < sizes.size(); ++i) CHECK(sizes[i] - sizes[i - 1] < first / 8);
  // Capacity doubles: few reallocations.
  CHECK(map.capacity() >= map.size());
  CHECK(map.num_reallocations() <= 6);
  // Renders, for looking at.
  auto r = map.Render(K, frames.back().T_wc).value();
  cv::imwrite(TmpPath("static_current.png"), r.color_bgr8);
  SE3 overview = frames[frames.size() / 2].T_wc * SE3(Eigen::Quaterniond::Identity(), Eigen::Vector3d(0, 0, -0.05));
  auto ov = map.Render(K, overview).value();
  cv::imwrite(TmpPath("static_overview.png"), ov.color_bgr8);
  CHECK(cv::countNonZero(ov.depth_m > 0) > 0);
}

TEST_CASE("mosaic: a hovering camera with no tremor adds no points after the first frame", "[mosaic]") {
  auto o = SmallScene(false);
  o.trajectory = sim::Trajectory::kHover;
  o.hover_tremor_m = 0;
  auto scene = sim::TissueScene::Create(test::CpuContext(), o).value();
  const auto frames = RenderFrames(scene, {0, 1, 2, 3});
  auto map = MakeMap();
  for (const auto& f : frames) REQUIRE(map.Integrate(f.color, f.depth, scene.rig().left, f.T_wc).ok());
  CHECK(map.size() == static_cast<std::size_t>(cv::countNonZero(frames[0].depth > 0)));
}

TEST_CASE("mosaic: deformation through a graph keeps canonical positions on the canonical surface", "[mosaic]") {
  auto scene = MakeScene(true);
  std::vector<int> idx;
  for (int i = 0; i <= 60; i += 6) idx.push_back(i);  // breathing peaks (3 mm) at frame 60
  const auto frames = RenderFrames(scene, idx);
  const CameraIntrinsics K = scene.rig().left;
  // Nodes from the canonical surface seen by all frames.
  const PointCloud surf = scene.CanonicalSurface();
  std::vector<Eigen::Vector3f> sub;
  for (std::size_t i = 0; i < surf.size(); i += 7) sub.push_back(surf.positions[i]);
  DeformationGraphOptions go;
  go.node_spacing = 0.005;
  auto graph = DeformationGraph::Build(test::CpuContext(), sub, go);
  REQUIRE(graph.ok());
  auto with = MakeMap();
  auto without = MakeMap();
  for (const auto& f : frames) {
    std::vector<Eigen::Vector3f> d(graph->num_nodes());
    for (int i = 0; i < graph->num_nodes(); ++i) {
      const Eigen::Vector3d x = graph->nodes()[i].cast<double>();
      d[i] = (scene.DeformedPosition(x, f.t) - x).cast<float>();
    }
    auto disp = UploadPoints(test::CpuContext(), d).value();
    REQUIRE(with.Integrate(f.color, f.depth, K, f.T_wc, &*graph, &disp).ok());
    REQUIRE(without.Integrate(f.color, f.depth, K, f.T_wc).ok());
  }
  const auto pw = with.ToPointCloud().value();
  const auto po = without.ToPointCloud().value();
  const Consistency cw = CheckSurface(pw, scene, frames.back(), K, 0.5e-3);
  const Consistency co = CheckSurface(po, scene, frames.back(), K, 0.5e-3);
  INFO("with graph: median " << cw.median_err << " p99 " << cw.p99_err << " off " << cw.frac_off << " n " << pw.size());
  INFO("rigid: median " << co.median_err << " p99 " << co.p99_err << " off " << co.frac_off << " n " << po.size());
  std::printf("mosaic deformation: with graph %zu points, median %.1f um, p99 %.1f um, off %.4f; rigid %zu points, "
              "median %.1f um, off %.4f\n",
              pw.size(), cw.median_err * 1e6, cw.p99_err * 1e6, cw.frac_off, po.size(), co.median_err * 1e6, co.frac_off);
  CHECK(cw.median_err < 1e-4);
  CHECK(cw.frac_off < 0.01);
  CHECK(co.frac_off > 0.2);  // ignoring the deformation leaves points off the surface
  CHECK(pw.size() < po.size());  // and makes layers: more points for the same area
  // Render of the deformed template from the last camera matches the GT depth.
  {
    std::vector<Eigen::Vector3f> d(graph->num_nodes());
    for (int i = 0; i < graph->num_nodes(); ++i) {
      const Eigen::Vector3d x = graph->nodes()[i].cast<double>();
      d[i] = (scene.DeformedPosition(x, frames.back().t) - x).cast<float>();
    }
    auto disp = UploadPoints(test::CpuContext(), d).value();
    auto r = with.Render(K, frames.back().T_wc, &*graph, &disp).value();
    cv::Mat both = (r.depth_m > 0) & (frames.back().depth > 0);
    cv::Mat err;
    cv::absdiff(r.depth_m, frames.back().depth, err);
    CHECK(cv::countNonZero(both) > 0.9 * cv::countNonZero(frames.back().depth > 0));
    CHECK(cv::mean(err, both)[0] < 1e-4);
  }
}

TEST_CASE("mosaic: multi-band blending is sharper than linear blending", "[mosaic]") {
  auto scene = MakeScene(false);
  std::vector<int> idx;
  for (int i = 0; i < 40; i += 2) idx.push_back(i);
  const auto frames = RenderFrames(scene, idx);
  const CameraIntrinsics K = scene.rig().left;
  for (double jitter_px : {0.0, 0.7}) {
    auto mbb = MakeMap(ColorBlending::kMultiBand);
    auto lin = MakeMap(ColorBlending::kLinear);
    std::mt19937 rng(3);
    const double z = 0.055;
    for (const auto& f : frames) {
      // A pose error of about `jitter_px` pixels (rotation and translation), as tracking leaves it.
      const SE3 T = Jitter(f.T_wc, rng, jitter_px / K.fx, jitter_px * z / K.fx);
      REQUIRE(mbb.Integrate(f.color, f.depth, K, T).ok());
      REQUIRE(lin.Integrate(f.color, f.depth, K, T).ok());
    }
    const GtFrame& view = frames[frames.size() / 2];
    const Sharpness sm = MeasureSharpness(mbb, view, K);
    const Sharpness sl = MeasureSharpness(lin, view, K);
    INFO("jitter " << jitter_px << " px: MBB " << sm.mosaic << " linear " << sl.mosaic << " reference "
                   << sm.reference << " (abs err " << sm.mean_abs_err << " / " << sl.mean_abs_err << ")");
    CHECK(sm.mosaic > 1.1 * sl.mosaic);
    CHECK(sm.mosaic < 1.5 * sm.reference);  // sharper, not noisier than the camera
    std::printf("mosaic sharpness, jitter %.1f px: MBB %.1f linear %.1f reference %.1f (ratio %.3f / %.3f)\n",
                jitter_px, sm.mosaic, sl.mosaic, sm.reference, sm.ratio, sl.ratio);
    if (jitter_px > 0) {
      cv::imwrite(TmpPath("mbb.png"), mbb.Render(K, view.T_wc).value().color_bgr8);
      cv::imwrite(TmpPath("linear.png"), lin.Render(K, view.T_wc).value().color_bgr8);
      cv::imwrite(TmpPath("reference.png"), view.color);
    }
  }
}

TEST_CASE("mosaic: PLY export round-trips; mesh export", "[mosaic]") {
  auto scene = MakeScene(false);
  const auto frames = RenderFrames(scene, {0, 4});
  const CameraIntrinsics K = scene.rig().left;
  auto map = MakeMap();
  for (const auto& f : frames) REQUIRE(map.Integrate(f.color, f.depth, K, f.T_wc).ok());
  const auto pc = map.ToPointCloud().value();
  const std::string path = TmpPath("mosaic.ply");
  REQUIRE(map.ExportPly(path).ok());
  auto back = io::ReadPly(path);
  REQUIRE(back.ok());
  REQUIRE(back->size() == pc.size());
  for (std::size_t i = 0; i < pc.size(); ++i) {
    REQUIRE(back->positions[i] == pc.positions[i]);
    REQUIRE(back->normals[i] == pc.normals[i]);
    REQUIRE(back->colors[i].r == pc.colors[i].r);
    REQUIRE(back->colors[i].g == pc.colors[i].g);
    REQUIRE(back->colors[i].b == pc.colors[i].b);
  }
  CHECK(back->scalars.at("tsdf_weight") == pc.scalars.at("tsdf_weight"));
  // Canonical positions are in the world frame of the poses: frame 0's points unproject its depth.
  const Eigen::Vector3d p0 = frames[0].T_wc * K.Unproject(160, 120, frames[0].depth.at<float>(120, 160));
  double best = 1e9;
  for (const auto& p : pc.positions) best = std::min(best, (p.cast<double>() - p0).norm());
  CHECK(best < 1e-4);
  const std::string mpath = TmpPath("mosaic_mesh.ply");
  REQUIRE(map.ExportMeshPly(mpath, K, frames[0].T_wc).ok());
  std::vector<io::Triangle> faces;
  auto mesh = io::ReadPly(mpath, &faces);
  REQUIRE(mesh.ok());
  CHECK(faces.size() > mesh->size());  // about two triangles per vertex on a surface
  CHECK(map.ExportPly("/nonexistent_dir/x.ply").code() != StatusCode::kOk);
}

TEST_CASE("mosaic: max_points caps the map and counts the dropped points", "[mosaic]") {
  auto scene = MakeScene(false);
  const auto f = RenderFrames(scene, {0})[0];
  TemplateMapOptions o;
  o.max_points = 1000;
  o.initial_capacity = 16;
  auto map = TemplateMap::Create(test::CpuContext(), o).value();
  REQUIRE(map.Integrate(f.color, f.depth, scene.rig().left, f.T_wc).ok());
  CHECK(map.size() == 1000);
  CHECK(map.last_stats().points_dropped == static_cast<std::size_t>(cv::countNonZero(f.depth > 0)) - 1000);
  map.Clear();
  CHECK(map.size() == 0);
}

TEST_CASE("mosaic: the planar TSDF averages depth noise over the views", "[mosaic]") {
  auto scene = MakeScene(false);
  std::vector<int> idx;
  for (int i = 0; i < 16; ++i) idx.push_back(i);
  const auto frames = RenderFrames(scene, idx);
  const CameraIntrinsics K = scene.rig().left;
  const double sigma = 2e-4;  // 0.2 mm depth noise per frame
  std::mt19937 rng(11);
  std::normal_distribution<float> noise(0.f, static_cast<float>(sigma));
  auto map = MakeMap();
  auto single = MakeMap();
  for (std::size_t k = 0; k < frames.size(); ++k) {
    cv::Mat d = frames[k].depth.clone();
    for (int y = 0; y < d.rows; ++y)
      for (int x = 0; x < d.cols; ++x)
        if (d.at<float>(y, x) > 0) d.at<float>(y, x) += noise(rng);
    REQUIRE(map.Integrate(frames[k].color, d, K, frames[k].T_wc).ok());
    if (k == 0) REQUIRE(single.Integrate(frames[k].color, d, K, frames[k].T_wc).ok());
  }
  const Consistency fused = CheckSurface(map.ToPointCloud().value(), scene, frames.back(), K, 3 * sigma);
  const Consistency one = CheckSurface(single.ToPointCloud().value(), scene, frames.back(), K, 3 * sigma);
  std::printf("mosaic depth noise 0.2 mm: single frame median %.1f um, fused over %zu frames median %.1f um\n",
              one.median_err * 1e6, frames.size(), fused.median_err * 1e6);
  CHECK(one.median_err > 0.5 * 0.674 * sigma);  // one noisy frame: about 0.674 sigma
  CHECK(fused.median_err < 0.5 * one.median_err);
  CHECK(fused.points_per_pixel < 1.6);
}
