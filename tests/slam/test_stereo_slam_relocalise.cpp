// Relocalisation of StereoSlam against stored keyframes (SlamTrackingOptions::relocalisation_*).
#include <catch2/catch.hpp>

#include <cmath>
#include <opencv2/core.hpp>

#include "nrslam/features/feature_matcher.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

struct Result {
  std::vector<StereoSlamFrame> frames;
  std::vector<SE3> gt;
  std::vector<int> keyframes_before_jump;
};

// Frames 0..25 in order, then the jump to 73, 74, 75 (the camera was not seen in between).
Result RunJump(const Context& ctx, int keyframes) {
  auto scene = sim::TissueScene::Create(ctx, test::RelocalisationScan());
  REQUIRE(scene.ok());
  auto slam = StereoSlam::Create(ctx, scene->rig(), test::RelocalisationOptions(keyframes));
  REQUIRE(slam.ok());
  Result r;
  std::vector<int> order;
  for (int i = 0; i <= 25; ++i) order.push_back(i);
  for (int i = 73; i <= 75; ++i) order.push_back(i);
  for (const int i : order) {
    if (i == 73) r.keyframes_before_jump = slam->keyframe_indices();
    auto f = scene->Render(i);
    REQUIRE(f.ok());
    auto out = slam->ProcessDepth(f->left, f->gt_depth, f->timestamp);
    REQUIRE(out.ok());
    r.frames.push_back(std::move(out).value());
    r.gt.push_back(*f->gt_T_world_camera);
  }
  return r;
}

}  // namespace

TEST_CASE("StereoSlam relocalises on a keyframe after a jump the last tracked frame cannot bridge", "[slam]") {
  auto ctx = test::CpuContext();
  const Result with = RunJump(ctx, 8);
  // The first pass is tracked, frame after frame, against the frame before it.
  for (int i = 0; i <= 25; ++i) {
    const auto& f = with.frames[i];
    INFO("frame " << i << " " << ToString(f.status) << " " << f.reason);
    REQUIRE(f.status != TrackingStatus::kLost);
    CHECK(!f.relocalised);
    CHECK(f.reference_index == i - 1);
    CHECK(f.T_world_camera.DistanceTo(with.gt[i]) < 2e-3);  // frame-to-frame drift over 30 mm of travel
  }
  // Keyframes: the first frame, then one per >= 5 mm of camera travel (1.2 mm per frame).
  const std::vector<int>& kf = with.keyframes_before_jump;
  INFO("keyframes: " << kf.size());
  REQUIRE(kf.size() >= 5);
  CHECK(kf.size() <= 8);
  CHECK(kf.front() <= 5);  // the oldest kept
  for (std::size_t k = 1; k < kf.size(); ++k) CHECK(kf[k] - kf[k - 1] >= 5);
  // The jump: placed against a keyframe of the start of the pass, in the same world frame.
  const auto& j = with.frames[26];
  INFO("jump frame: " << ToString(j.status) << " " << j.reason << ", reference " << j.reference_index);
  CHECK(j.status != TrackingStatus::kLost);
  CHECK(j.relocalised);
  CHECK(j.keyframes_tried >= 1);
  CHECK(j.reference_index >= 0);
  CHECK(j.reference_index <= 10);
  CHECK(j.T_world_camera.DistanceTo(with.gt[26]) < 1e-3);
  CHECK(j.T_world_camera.AngleTo(with.gt[26]) < 0.5 * M_PI / 180);
  bool has_stage = false;
  for (const auto& t : j.timings) has_stage = has_stage || t.stage == "relocalise";
  CHECK(has_stage);
  // Tracking goes on from the relocalised frame.
  for (int i = 27; i < 29; ++i) {
    const auto& f = with.frames[i];
    INFO("frame after the jump " << i << " " << ToString(f.status) << " " << f.reason);
    CHECK(f.status != TrackingStatus::kLost);
    CHECK(!f.relocalised);
    CHECK(f.reference_index == i - 1);  // the previous call (StereoSlamFrame::index counts the calls)
    CHECK(f.T_world_camera.DistanceTo(with.gt[i]) < 1e-3);
  }

  // Without keyframes the same jump is lost (the last tracked frame shares no surface with it),
  // and the pose stays the last good one.
  const Result without = RunJump(ctx, 0);
  const auto& l = without.frames[26];
  INFO("without keyframes: " << ToString(l.status) << " " << l.reason);
  CHECK(l.status == TrackingStatus::kLost);
  CHECK(!l.relocalised);
  CHECK(l.keyframes_tried == 0);
  CHECK(l.T_world_camera.DistanceTo(without.frames[25].T_world_camera) < 1e-12);
  CHECK(without.keyframes_before_jump.empty());
}

// Native ORB keeps its own feature data beside the OpenCV descriptors; the ranking probe (every 4th
// feature, descriptors only) is matched on the host against a keyframe's native set.
TEST_CASE("Relocalisation probe: a descriptor subset matches a native ORB set on the host", "[slam]") {
  auto ctx = test::CpuContext();
  sim::TissueSceneOptions so;  // 640 x 480 at the default 55 mm (native ORB finds few corners on
  so.breathing = false;        // the magnified texture of test::RelocalisationScan)
  auto scene = sim::TissueScene::Create(ctx, so).value();
  FeatureMatcherOptions fo;
  fo.type = FeatureType::kNativeOrb;
  FeatureMatcher fm = FeatureMatcher::Create(ctx, fo).value();
  auto a = fm.Detect(scene.Render(0).value().left).value();
  auto b = fm.Detect(scene.Render(2).value().left).value();
  REQUIRE(a.native);
  REQUIRE(b.keypoints.size() > 200);
  FeatureSet probe;
  for (std::size_t i = 0; i < b.keypoints.size(); i += 4) {
    probe.keypoints.push_back(b.keypoints[i]);
    probe.descriptors.push_back(b.descriptors.row(static_cast<int>(i)));
  }
  const FeatureMatches full = fm.Match(a, b).value();
  const FeatureMatches part = fm.Match(a, probe).value();
  INFO("full " << full.xa.size() << ", probe " << part.xa.size());
  REQUIRE(full.xa.size() >= 40);
  CHECK(part.xa.size() * 4 >= full.xa.size() / 2);  // about a quarter of the full count
  CHECK(part.xa.size() * 4 <= full.xa.size() * 2);
  // Most probe matches pair the same keypoints as a full match. Not all: the mutual check of a probe
  // feature runs against the probe only, which admits pairs the full set's check rejects (measured
  // 69 of 81 shared here), and the full matching is the native matcher's.
  int found = 0;
  for (std::size_t k = 0; k < part.xa.size(); ++k)
    for (std::size_t m = 0; m < full.xa.size(); ++m)
      if ((full.xa[m] - part.xa[k]).norm() < 1e-6 && (full.xb[m] - part.xb[k]).norm() < 1e-6) {
        ++found;
        break;
      }
  CHECK(found >= static_cast<int>(0.75 * part.xa.size()));
}

TEST_CASE("StereoSlam relocalisation: a frame no reference places stays lost with the attempts in its reason",
          "[slam]") {
  auto ctx = test::CpuContext();
  auto scene = sim::TissueScene::Create(ctx, test::RelocalisationScan()).value();
  StereoSlam slam = StereoSlam::Create(ctx, scene.rig(), test::RelocalisationOptions(8)).value();
  for (int i = 0; i <= 12; ++i) {
    auto f = scene.Render(i).value();
    REQUIRE(slam.ProcessDepth(f.left, f.gt_depth, f.timestamp).value().status != TrackingStatus::kLost);
  }
  auto f13 = scene.Render(13).value();
  const SE3 last = slam.ProcessDepth(f13.left, f13.gt_depth, f13.timestamp).value().T_world_camera;
  const std::vector<int> kf13 = slam.keyframe_indices();
  REQUIRE(kf13.size() >= 2);
  // Noise with the scene's depth: features, but nothing that matches any reference consistently.
  auto f14 = scene.Render(14).value();
  cv::Mat noise(f14.left.size(), f14.left.type());
  cv::RNG rng(14);
  rng.fill(noise, cv::RNG::UNIFORM, 0, 255);
  auto r = slam.ProcessDepth(noise, f14.gt_depth, f14.timestamp).value();
  INFO(r.reason);
  CHECK(r.status == TrackingStatus::kLost);
  CHECK(!r.relocalised);
  CHECK(!r.reason.empty());
  CHECK(r.T_world_camera.DistanceTo(last) < 1e-12);
  CHECK(slam.keyframe_indices() == kf13);  // a lost frame adds no keyframe
  // The next good frame is placed again (against the last tracked frame, 13).
  auto f15 = scene.Render(15).value();
  auto g = slam.ProcessDepth(f15.left, f15.gt_depth, f15.timestamp).value();
  INFO(g.reason);
  CHECK(g.status != TrackingStatus::kLost);
  CHECK(g.reference_index == 13);
  CHECK(g.T_world_camera.DistanceTo(*f15.gt_T_world_camera) < 1e-3);
}

// Keyframes that match but cannot place the frame: with max_translation_step = 4 mm the
// 1.2 mm steps of the scan are tracked, but a jump from frame 12 to frame 20 (9.6 mm) fails
// against the last tracked frame and against the keyframes tried (measured: too few nodes inside
// the EMDQ field or too few matches; a step that large would be implausible anyway).
// The failed attempts must leave the state exactly as it was: the next frame, 13, is then tracked
// against frame 12 with the same pose and displacements as in a run that never saw frame 20.
TEST_CASE("StereoSlam relocalisation: failed keyframe attempts leave the state as it was", "[slam]") {
  auto ctx = test::CpuContext();
  auto scene = sim::TissueScene::Create(ctx, test::RelocalisationScan()).value();
  StereoSlamOptions o = test::RelocalisationOptions(8);
  o.tracking.max_translation_step = 0.004;
  StereoSlam a = StereoSlam::Create(ctx, scene.rig(), o).value();
  StereoSlam b = StereoSlam::Create(ctx, scene.rig(), o).value();
  for (int i = 0; i <= 12; ++i) {
    auto f = scene.Render(i).value();
    INFO("frame " << i);
    REQUIRE(a.ProcessDepth(f.left, f.gt_depth, f.timestamp).value().status != TrackingStatus::kLost);
    REQUIRE(b.ProcessDepth(f.left, f.gt_depth, f.timestamp).value().status != TrackingStatus::kLost);
  }
  REQUIRE(a.keyframe_indices().size() >= 2);
  auto f20 = scene.Render(20).value();
  auto lost = a.ProcessDepth(f20.left, f20.gt_depth, f20.timestamp).value();
  INFO("frame 20: " << lost.reason);
  CHECK(lost.status == TrackingStatus::kLost);
  CHECK(lost.keyframes_tried >= 1);
  CHECK(lost.reason.find("relocalisation failed against") != std::string::npos);
  CHECK(lost.reference_index == 12);
  auto f13 = scene.Render(13).value();
  auto ra = a.ProcessDepth(f13.left, f13.gt_depth, f13.timestamp).value();
  auto rb = b.ProcessDepth(f13.left, f13.gt_depth, f13.timestamp).value();
  CHECK(ra.status == rb.status);
  CHECK(ra.reference_index == 12);
  CHECK(!ra.relocalised);
  CHECK(ra.T_world_camera.DistanceTo(rb.T_world_camera) < 1e-12);
  REQUIRE(ra.node_displacements.size() == rb.node_displacements.size());
  double worst = 0;
  for (std::size_t k = 0; k < ra.node_displacements.size(); ++k)
    worst = std::max(worst, static_cast<double>((ra.node_displacements[k] - rb.node_displacements[k]).norm()));
  CHECK(worst == 0.0);
  CHECK(a.keyframe_indices() == b.keyframe_indices());
}

TEST_CASE("StereoSlamOptions: relocalisation options are validated by name", "[slam]") {
  auto bad = [](auto edit, const char* field) {
    StereoSlamOptions o = StereoSlamOptions::Default();
    edit(o);
    const Status s = o.Validate();
    INFO(s.message());
    CHECK(s.code() == StatusCode::kInvalidArgument);
    CHECK(s.message().find(field) != std::string::npos);
  };
  bad([](StereoSlamOptions& o) { o.tracking.relocalisation_keyframes = -1; }, "relocalisation_keyframes");
  bad([](StereoSlamOptions& o) { o.tracking.keyframe_min_translation = 0; }, "keyframe_min_translation");
  bad([](StereoSlamOptions& o) { o.tracking.keyframe_min_translation = std::nan(""); }, "keyframe_min_translation");
  bad([](StereoSlamOptions& o) { o.tracking.keyframe_min_rotation_deg = -1; }, "keyframe_min_rotation_deg");
  bad([](StereoSlamOptions& o) { o.tracking.relocalisation_candidates = 0; }, "relocalisation_candidates");
  StereoSlamOptions ok = StereoSlamOptions::Default();
  ok.tracking.relocalisation_keyframes = 0;  // off is valid
  CHECK(ok.Validate().ok());
}

// Real data: after frames 0-60 of the SCARED sequence (the camera moves about 37 mm away from
// frame 15's view), frame 15 is given again. The last tracked frame cannot place it; a keyframe
// of the first pass can, and the pose must come back to the one frame 15 had then (same image,
// same world frame; the tissue's motion since is small). 16 keyframes keep frames back to 0 at
// this camera speed (8 would keep 27-52 only: then frame 15 stays lost and frame 16 is placed on
// keyframe 27, measured in docs/stereo_slam.md).
TEST_CASE("StereoSlam on SCARED: a view seen 45 frames earlier is relocalised on its keyframe", "[slam][data]") {
  auto dir = test::DataPath("scared_seq_camp2", "SCARED relocalisation test");
  if (!dir) return;
  auto ctx = test::CpuContext();
  auto reader = io::OpenSequence(*dir);
  REQUIRE(reader.ok());
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.mosaic_enabled = false;
  o.tracking.relocalisation_keyframes = 16;
  StereoSlam slam = StereoSlam::Create(ctx, (*reader)->info().rig, o).value();
  SE3 first_pass_15;
  for (int i = 0; i <= 60; ++i) {
    auto f = (*reader)->Read(i);
    REQUIRE(f.ok());
    auto r = slam.Process(f->left, f->right, f->timestamp);
    REQUIRE(r.ok());
    INFO("frame " << i << ": " << r->reason);
    REQUIRE(r->status != TrackingStatus::kLost);
    if (i == 15) first_pass_15 = r->T_world_camera;
  }
  const cv::Size size((*reader)->info().width, (*reader)->info().height);
  const SE3 at_60 = slam.ProcessDepth(cv::Mat::zeros(size, CV_8UC3), cv::Mat::zeros(size, CV_32FC1), 99.0)
                        .value()
                        .T_world_camera;  // a lost frame: the pose stays frame 60's
  REQUIRE(at_60.DistanceTo(first_pass_15) > 0.02);
  auto f15 = (*reader)->Read(15);
  REQUIRE(f15.ok());
  auto r = slam.Process(f15->left, f15->right, 100.0);
  REQUIRE(r.ok());
  INFO("re-fed frame 15: " << ToString(r->status) << " " << r->reason << ", reference " << r->reference_index);
  CHECK(r->status != TrackingStatus::kLost);
  CHECK(r->relocalised);
  CHECK(r->reference_index <= 20);
  CHECK(r->T_world_camera.DistanceTo(first_pass_15) < 1e-3);
  CHECK(r->T_world_camera.AngleTo(first_pass_15) < 0.5 * M_PI / 180);
}
