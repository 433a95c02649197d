// Tests of the sequence generators behind nrslam_sim: the folder layout, determinism for a seed
// (byte-identical files), and errors.
#include <catch2/catch.hpp>

#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>
#include <unistd.h>

#include <opencv2/core.hpp>

#include "nrslam/io/ply.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/io/trajectory.hpp"
#include "nrslam/sim/generate.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
namespace fs = std::filesystem;

namespace {

struct TempDir {
  fs::path path;
  explicit TempDir(const std::string& name)
      : path(fs::temp_directory_path() / ("nrslam_sim_test_" + std::to_string(::getpid()) + "_" + name)) {
    fs::remove_all(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

std::string Slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

sim::TissueSceneOptions Tiny() {
  sim::TissueSceneOptions o;
  o.width = 160;
  o.height = 120;
  o.focal_px = 125;
  o.heartbeat = true;
  o.tool = true;
  return o;
}

}  // namespace

TEST_CASE("sim generate: a tissue sequence has the nrslam layout and is byte-identical for a seed", "[sim]") {
  TempDir a("a"), b("b"), c("c");
  const Context ctx = test::CpuContext();
  int calls = 0;
  auto sa = sim::GenerateTissueSequence(ctx, Tiny(), 4, a.path.string(), [&](int done, int total) {
    ++calls;
    CHECK(total == 4);
    CHECK(done == calls);
  });
  REQUIRE(sa.ok());
  CHECK(calls == 4);
  CHECK(sa->frames == 4);
  auto sb = sim::GenerateTissueSequence(ctx, Tiny(), 4, b.path.string());
  REQUIRE(sb.ok());
  const char* files[] = {"calibration.yaml", "timestamps.txt", "left/000000.png", "right/000003.png",
                         "gt/depth/000002.tiff", "gt/canonical/000001.tiff", "gt/canonical_right/000003.tiff",
                         "gt/poses.txt", "gt/canonical_surface.ply"};
  for (const char* f : files) {
    INFO(f);
    REQUIRE(fs::exists(a.path / f));
    CHECK(Slurp(a.path / f) == Slurp(b.path / f));
  }
  CHECK_FALSE(fs::exists(a.path / "left/000004.png"));
  auto cloud = io::ReadPly((a.path / "gt/canonical_surface.ply").string());
  REQUIRE(cloud.ok());
  CHECK(cloud->size() == sa->surface_points);
  auto poses = io::ReadTumTrajectory((a.path / "gt/poses.txt").string());
  REQUIRE(poses.ok());
  REQUIRE(poses->size() == 4);
  CHECK((*poses)[0].T_world_camera.DistanceTo(SE3::Identity()) < 1e-9);  // world = left camera at frame 0
  CHECK((*poses)[3].T_world_camera.DistanceTo(SE3::Identity()) > 0.0009);  // scan moves >= 0.3 mm per frame
  // Another seed: other images.
  auto o = Tiny();
  o.seed = 9;
  REQUIRE(sim::GenerateTissueSequence(ctx, o, 2, c.path.string()).ok());
  CHECK(Slurp(a.path / "left/000001.png") != Slurp(c.path / "left/000001.png"));
}

TEST_CASE("sim generate: a casting sequence has color, depth, thermal and GT temperature", "[sim]") {
  TempDir a("cast");
  sim::CastingSceneOptions o;
  o.width = 160;
  o.height = 120;
  o.focal_px = 131.25;
  auto s = sim::GenerateCastingSequence(test::CpuContext(), o, 3, a.path.string());
  REQUIRE(s.ok());
  for (const char* f : {"calibration.yaml", "color/000002.png", "depth/000002.png", "thermal/000002.tiff",
                        "gt/temperature/000002.tiff", "gt/depth/000000.tiff", "gt/poses.txt", "gt/canonical_surface.ply"}) {
    INFO(f);
    CHECK(fs::exists(a.path / f));
  }
  auto cloud = io::ReadPly((a.path / "gt/canonical_surface.ply").string());
  REQUIRE(cloud.ok());
  CHECK(cloud->scalars.count("temperature") == 1);
}

TEST_CASE("sim generate: bad arguments are typed errors", "[sim]") {
  TempDir a("bad");
  const Context ctx = test::CpuContext();
  auto zero = sim::GenerateTissueSequence(ctx, Tiny(), 0, a.path.string());
  REQUIRE_FALSE(zero.ok());
  CHECK(zero.status().code() == StatusCode::kInvalidArgument);
  CHECK(zero.status().message().find("frames") != std::string::npos);
  auto o = Tiny();
  o.noise_sigma = -2;
  auto bad = sim::GenerateTissueSequence(ctx, o, 2, a.path.string());
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().message().find("noise_sigma") != std::string::npos);
  // A folder that already holds a sequence is refused, naming it.
  REQUIRE(sim::GenerateTissueSequence(ctx, Tiny(), 1, a.path.string()).ok());
  auto again = sim::GenerateTissueSequence(ctx, Tiny(), 1, a.path.string());
  REQUIRE_FALSE(again.ok());
  CHECK(again.status().message().find(a.path.string()) != std::string::npos);
}

TEST_CASE("sim generate: generated sequences read back through io::OpenSequence", "[sim]") {
  const Context ctx = test::CpuContext();
  SECTION("tissue (stereo)") {
    TempDir a("read_tissue");
    auto o = Tiny();
    auto scene = sim::TissueScene::Create(ctx, o);
    REQUIRE(scene.ok());
    REQUIRE(sim::GenerateTissueSequence(ctx, o, 3, a.path.string()).ok());
    auto reader = io::OpenSequence(a.path.string());
    REQUIRE(reader.ok());
    const io::SequenceInfo& info = (*reader)->info();
    CHECK(info.kind == io::SequenceKind::kStereo);
    CHECK(info.format == io::SequenceFormat::kNrslam);
    CHECK(info.num_frames == 3);
    CHECK(info.width == o.width);
    CHECK(info.height == o.height);
    CHECK(info.rig.left.fx == Approx(o.focal_px));
    CHECK(info.rig.baseline == Approx(o.baseline_m));
    CHECK(info.has_ground_truth);
    for (int i = 0; i < 3; ++i) {
      auto expected = scene->Render(i);
      auto f = (*reader)->Read(i);
      REQUIRE(expected.ok());
      REQUIRE(f.ok());
      CHECK(cv::norm(f->left, expected->left, cv::NORM_INF) == 0);
      CHECK(cv::norm(f->right, expected->right, cv::NORM_INF) == 0);
      CHECK(cv::norm(f->gt_depth, expected->gt_depth, cv::NORM_INF) == 0);
      CHECK(cv::norm(f->gt_canonical, expected->gt_canonical, cv::NORM_INF) == 0);
      CHECK(cv::norm(f->gt_canonical_right, expected->gt_canonical_right, cv::NORM_INF) == 0);
      REQUIRE(f->gt_T_world_camera.has_value());
      CHECK(f->gt_T_world_camera->DistanceTo(*expected->gt_T_world_camera) < 1e-6);
      CHECK(f->timestamp == Approx(scene->FrameTime(i)).margin(1e-6));
    }
    auto surface = (*reader)->ReadCanonicalSurface();
    REQUIRE(surface.ok());
    CHECK(surface->size() == scene->CanonicalSurface().size());
  }
  SECTION("casting (RGB-D)") {
    TempDir a("read_cast");
    sim::CastingSceneOptions o;
    o.width = 160;
    o.height = 120;
    o.focal_px = 131.25;
    auto scene = sim::CastingScene::Create(ctx, o, 2);
    REQUIRE(scene.ok());
    REQUIRE(sim::GenerateCastingSequence(ctx, o, 3, a.path.string()).ok());
    auto reader = io::OpenSequence(a.path.string());
    REQUIRE(reader.ok());
    const io::SequenceInfo& info = (*reader)->info();
    CHECK(info.kind == io::SequenceKind::kRgbd);
    CHECK(info.num_frames == 3);
    CHECK(info.intrinsics.fx == Approx(o.focal_px));
    CHECK(info.depth_scale == Approx(o.depth_scale));
    CHECK(info.has_thermal);
    auto expected = scene->Render(2);
    auto f = (*reader)->Read(2);
    REQUIRE(expected.ok());
    REQUIRE(f.ok());
    CHECK(cv::norm(f->color, expected->color, cv::NORM_INF) == 0);
    CHECK(cv::norm(f->depth, expected->depth, cv::NORM_INF) <= 0.5 * o.depth_scale + 1e-7);  // uint16 quantisation
    CHECK(cv::norm(f->thermal, expected->thermal, cv::NORM_INF) == 0);
    CHECK(cv::norm(f->gt_temperature, expected->gt_temperature, cv::NORM_INF) == 0);
  }
}
