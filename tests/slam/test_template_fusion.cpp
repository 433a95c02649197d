// Depth fusion into the StereoSlam tracking template (SlamTemplateOptions::fuse_depth): on a rigid
// scene with noisy depth, fused template points end closer to the truth than points that keep the
// depth of their first frame; with the switch off the template points never move; the truncation
// gate; option validation.
#include <catch2/catch.hpp>

#include <cmath>
#include <opencv2/core.hpp>

#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

constexpr int kFrames = 8;
constexpr double kDepthNoise = 3e-4;  // metres, per pixel and frame, independent

sim::TissueSceneOptions RigidScan() {
  sim::TissueSceneOptions o;
  o.width = 320;
  o.height = 240;
  o.focal_px = 250;
  o.noise_sigma = 1.0;
  o.breathing = false;  // rigid tissue
  o.trajectory = sim::Trajectory::kScan;
  o.camera_speed_m_per_frame = 0.0004;
  return o;
}

// Mean |depth - truth| over the pixels where both have depth.
double MeanDepthError(const cv::Mat& depth, const cv::Mat& truth) {
  double s = 0;
  long n = 0;
  for (int v = 0; v < depth.rows; ++v)
    for (int u = 0; u < depth.cols; ++u) {
      const float z = depth.at<float>(v, u), t = truth.at<float>(v, u);
      if (!(z > 0 && t > 0)) continue;
      s += std::abs(z - t);
      ++n;
    }
  return n ? s / static_cast<double>(n) : 0;
}

StereoSlamOptions FusionOptions(bool fuse) {
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.stereo.max_disparity = 64;
  o.templ.stride = 6;
  o.templ.cell_px = 6;
  o.mosaic_enabled = false;  // not needed here (keeps the test fast)
  o.templ.fuse_depth = fuse;
  return o;
}

struct FusionRun {
  std::vector<StereoSlamFrame> frames;
  std::vector<Eigen::Vector3f> first_points;  // template points right after frame 0
  std::vector<Eigen::Vector3f> truth;         // their true positions (world = camera 0)
  std::vector<Eigen::Vector3f> final_points;  // deformed template points after the last frame
  std::vector<Eigen::Vector3f> final_canonical;
  std::vector<float> final_weights;
  cv::Mat last_depth, last_gt_depth, reference_depth;  // the last frame's input, truth, and reference_depth()
};

enum class Noise { kWhite, kSmooth };

// The renderer's depth with the same noise sequence in every run (seeded per frame).
// kWhite: independent per pixel; kSmooth: a low-frequency field (wavelengths ~60-90 px, new phases
// every frame), the kind of correlated error stereo depth has.
FusionRun RunFusion(const StereoSlamOptions& opt, int frames = kFrames, Noise kind = Noise::kWhite) {
  auto ctx = test::CpuContext();
  auto scene = sim::TissueScene::Create(ctx, RigidScan());
  REQUIRE(scene.ok());
  auto slam = StereoSlam::Create(ctx, scene->rig(), opt);
  REQUIRE(slam.ok());
  const CameraIntrinsics& K = scene->rig().left;
  FusionRun run;
  for (int i = 0; i < frames; ++i) {
    auto f = scene->Render(i);
    REQUIRE(f.ok());
    cv::Mat noise(f->gt_depth.size(), CV_32FC1);
    cv::RNG rng(1000 + i);
    if (kind == Noise::kWhite) {
      rng.fill(noise, cv::RNG::NORMAL, 0.0, kDepthNoise);
    } else {
      const double a = rng.uniform(0.0, 2 * M_PI), b = rng.uniform(0.0, 2 * M_PI);
      for (int v = 0; v < noise.rows; ++v)
        for (int u = 0; u < noise.cols; ++u)
          noise.at<float>(v, u) = static_cast<float>(1.4 * kDepthNoise * std::sin(2 * M_PI * u / 90.0 + a) *
                                                     std::cos(2 * M_PI * v / 60.0 + b));
    }
    cv::Mat depth = f->gt_depth.clone();
    for (int v = 0; v < depth.rows; ++v)
      for (int u = 0; u < depth.cols; ++u) {
        float& z = depth.at<float>(v, u);
        if (z > 0) z += noise.at<float>(v, u);
      }
    auto r = slam->ProcessDepth(f->left, depth, f->timestamp);
    REQUIRE(r.ok());
    INFO("frame " << i << " " << ToString(r->status) << " " << r->reason);
    REQUIRE(r->status != TrackingStatus::kLost);
    if (i == 0) {
      REQUIRE(r->initialised_template);
      run.first_points = slam->template_points();
      for (const SlamNewPoint& p : r->new_points) {
        const float z = f->gt_depth.at<float>(p.v, p.u);
        REQUIRE(z > 0);
        run.truth.push_back(K.Unproject(p.u, p.v, z).cast<float>());
      }
      REQUIRE(run.truth.size() == run.first_points.size());
    }
    run.frames.push_back(std::move(r).value());
    run.last_depth = depth;
    run.last_gt_depth = f->gt_depth;
  }
  run.reference_depth = slam->reference_depth().clone();
  auto deformed = slam->DeformedTemplatePoints();
  REQUIRE(deformed.ok());
  run.final_points = std::move(deformed).value();
  run.final_canonical = slam->template_points();
  run.final_weights = slam->template_weights();
  REQUIRE(run.final_weights.size() == run.final_canonical.size());
  return run;
}

// Mean distance of the first frame's points to the truth, after frame 0 and after the last frame.
double MeanError(const std::vector<Eigen::Vector3f>& pts, const std::vector<Eigen::Vector3f>& truth) {
  double s = 0;
  for (std::size_t i = 0; i < truth.size(); ++i) s += (pts[i] - truth[i]).norm();
  return s / static_cast<double>(truth.size());
}

}  // namespace

TEST_CASE("StereoSlam template fusion: fused points end closer to the truth; off keeps them", "[slam]") {
  const FusionRun off = RunFusion(FusionOptions(false));
  const FusionRun on = RunFusion(FusionOptions(true));
  const std::size_t n0 = on.first_points.size();
  REQUIRE(n0 > 1000);
  REQUIRE(off.first_points.size() == n0);

  // Frame 0 is the same in both runs: the template comes from its noisy depth.
  const double e0 = MeanError(on.first_points, on.truth);
  CHECK(e0 == Catch::Detail::Approx(MeanError(off.first_points, off.truth)));
  CHECK(e0 > 0.5 * kDepthNoise);  // about 0.8 sigma of depth noise, mostly along the ray
  CHECK(e0 < 1.5 * kDepthNoise);

  // Off: the template points never move (the behaviour before fusion), weights stay 1, no stage.
  for (std::size_t i = 0; i < n0; ++i) REQUIRE(off.final_canonical[i] == off.first_points[i]);
  for (float w : off.final_weights) REQUIRE(w == 1.f);
  for (const auto& f : off.frames) {
    CHECK(f.points_fused == 0);
    for (const auto& t : f.timings) CHECK(t.stage != "fusion");
  }

  // On: up to 8 observations per point: the error falls well below that of one frame.
  const double e_off = MeanError(off.final_points, off.truth);
  const double e_on = MeanError(on.final_points, on.truth);
  INFO("mean error: frame 0 " << e0 * 1e3 << " mm, last frame unfused " << e_off * 1e3 << " mm, fused " << e_on * 1e3
                              << " mm");
  CHECK(e_off > 0.8 * e0);
  CHECK(e_on < 0.6 * e_off);
  float wmax = 0;
  for (std::size_t i = 0; i < n0; ++i) wmax = std::max(wmax, on.final_weights[i]);
  CHECK(wmax == static_cast<float>(kFrames));  // seen in every frame, one observation each
  for (std::size_t i = 1; i < on.frames.size(); ++i) {
    CHECK(on.frames[i].points_fused > static_cast<int>(n0 / 2));
    bool stage = false;
    for (const auto& t : on.frames[i].timings) stage = stage || t.stage == "fusion";
    CHECK(stage);
  }
}

TEST_CASE("StereoSlam template fusion: the truncation gate and the weight cap", "[slam]") {
  // A band far below the depth noise: only the few points whose depth happens to agree are fused.
  StereoSlamOptions tight = FusionOptions(true);
  tight.templ.fusion_truncation = 1e-5;
  const FusionRun t = RunFusion(tight, 4);
  const std::size_t n0 = t.first_points.size();
  for (std::size_t i = 1; i < t.frames.size(); ++i) CHECK(t.frames[i].points_fused < static_cast<int>(n0 / 10));
  double moved = 0;
  for (std::size_t i = 0; i < n0; ++i) moved = std::max(moved, double((t.final_canonical[i] - t.first_points[i]).norm()));
  CHECK(moved < 5e-5);  // each merge moves a point by less than half the band

  StereoSlamOptions capped = FusionOptions(true);
  capped.templ.fusion_weight_cap = 3;
  const FusionRun c = RunFusion(capped, 5);
  float wmax = 0;
  for (float w : c.final_weights) wmax = std::max(wmax, w);
  CHECK(wmax == 3.f);
}

TEST_CASE("StereoSlam template fusion options are validated by name", "[slam]") {
  StereoSlamOptions o = StereoSlamOptions::Default();
  CHECK(o.templ.fuse_depth);
  CHECK(StereoSlamOptions::Paper().templ.fuse_depth);  // the seed merges depth into its template
  CHECK(o.Validate().ok());
  o.templ.fusion_truncation = 0;
  CHECK(o.Validate().message().find("templ.fusion_truncation") != std::string::npos);
  o.templ.fusion_truncation = std::nan("");
  CHECK(o.Validate().message().find("templ.fusion_truncation") != std::string::npos);
  o = StereoSlamOptions::Default();
  o.templ.fusion_weight_cap = 0.5;
  CHECK(o.Validate().message().find("templ.fusion_weight_cap") != std::string::npos);
  o.templ.fusion_weight_cap = INFINITY;
  CHECK(o.Validate().message().find("templ.fusion_weight_cap") != std::string::npos);
  o.templ.fuse_depth = false;  // off: the band and cap are still checked (they must stay valid)
  CHECK(!o.Validate().ok());
  StereoRig rig;
  rig.left = {64, 48, 50, 50, 32, 24};
  rig.baseline = 0.005;
  REQUIRE(rig.Validate().ok());
  CHECK(StereoSlam::Create(test::CpuContext(), rig, o).status().message().find("fusion_weight_cap") != std::string::npos);
}

TEST_CASE("StereoSlam template fusion: the reference depth is corrected by the fused template", "[slam]") {
  // Low-frequency depth error that changes from frame to frame: the template averages it out, so
  // the corrected reference depth is closer to the truth than the frame's own depth.
  const FusionRun on = RunFusion(FusionOptions(true), 6, Noise::kSmooth);
  const double raw = MeanDepthError(on.last_depth, on.last_gt_depth);
  const double ref = MeanDepthError(on.reference_depth, on.last_gt_depth);
  INFO("last frame's depth error " << raw * 1e3 << " mm, reference depth " << ref * 1e3 << " mm");
  CHECK(raw > 0.5 * kDepthNoise);
  CHECK(ref < 0.75 * raw);  // 0.53 measured
  // Pixels without depth stay without depth.
  for (int v = 0; v < on.last_depth.rows; ++v)
    for (int u = 0; u < on.last_depth.cols; ++u)
      if (!(on.last_depth.at<float>(v, u) > 0)) REQUIRE(on.reference_depth.at<float>(v, u) == 0.f);

  // Off (or fusion off): the reference depth is the frame's own depth.
  StereoSlamOptions plain = FusionOptions(true);
  plain.templ.fused_reference_depth = false;
  CHECK(!StereoSlamOptions::Paper().templ.fused_reference_depth);
  for (const StereoSlamOptions& o : {plain, FusionOptions(false)}) {
    const FusionRun r = RunFusion(o, 2, Noise::kSmooth);
    REQUIRE(r.reference_depth.size() == r.last_depth.size());
    CHECK(cv::norm(r.reference_depth, r.last_depth, cv::NORM_INF) == 0.0);
  }
}
