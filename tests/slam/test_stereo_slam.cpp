#include <catch2/catch.hpp>

#include <Eigen/Geometry>
#include <opencv2/imgproc.hpp>

#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/evaluation.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

sim::TissueSceneOptions SmallScene() {
  sim::TissueSceneOptions o;
  o.width = 320;
  o.height = 240;
  o.focal_px = 250;
  o.noise_sigma = 1.0;
  o.breathing = false;
  return o;
}

StereoSlamOptions SmallOptions() {
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.stereo.max_disparity = 64;
  o.templ.stride = 6;
  o.templ.cell_px = 6;
  return o;
}

struct Run {
  std::vector<StereoSlamFrame> frames;
  std::vector<io::Frame> gt;
};

// Runs StereoSlam with the renderer's GT depth (ProcessDepth) over `n` frames.
Run RunScene(const Context& ctx, const sim::TissueSceneOptions& so, const StereoSlamOptions& opt, int n,
             StereoSlam* out_slam = nullptr, sim::TissueScene* out_scene = nullptr) {
  auto scene = sim::TissueScene::Create(ctx, so);
  REQUIRE(scene.ok());
  auto slam = StereoSlam::Create(ctx, scene->rig(), opt);
  REQUIRE(slam.ok());
  Run run;
  for (int i = 0; i < n; ++i) {
    auto f = scene->Render(i);
    REQUIRE(f.ok());
    auto r = slam->ProcessDepth(f->left, f->gt_depth, f->timestamp);
    REQUIRE(r.ok());
    run.frames.push_back(std::move(r).value());
    run.gt.push_back(std::move(f).value());
  }
  if (out_slam) *out_slam = std::move(slam).value();
  if (out_scene) *out_scene = std::move(scene).value();
  return run;
}

double MaxDisplacement(const StereoSlamFrame& f) {
  double m = 0;
  for (const auto& d : f.node_displacements) m = std::max(m, static_cast<double>(d.norm()));
  return m;
}

// The rigid scan of the rigid-motion cases: 10 frames at 0.6 mm per frame, no breathing.
Run RunRigidScan(const Context& ctx, const StereoSlamOptions& opt) {
  auto so = SmallScene();
  so.trajectory = sim::Trajectory::kScan;
  so.camera_speed_m_per_frame = 0.0006;
  return RunScene(ctx, so, opt, 10);
}

// The bounds every configuration meets on it, frame by frame; `extra(i, f)` adds checks.
template <typename Extra>
void CheckRigidScan(const Run& run, Extra extra) {
  for (std::size_t i = 0; i < run.frames.size(); ++i) {
    const auto& f = run.frames[i];
    INFO("frame " << i << " " << ToString(f.status) << " " << f.reason);
    CHECK(f.status == TrackingStatus::kOk);
    extra(i, f);
    CHECK(MaxDisplacement(f) < 4e-4);  // nearest-pixel lifting of the matches
    const SE3& gt = *run.gt[i].gt_T_world_camera;
    CHECK(f.T_world_camera.DistanceTo(gt) < 3e-4);
    CHECK(f.T_world_camera.AngleTo(gt) < 0.3 * M_PI / 180);
  }
}
void CheckRigidScan(const Run& run) {
  CheckRigidScan(run, [](std::size_t, const StereoSlamFrame&) {});
}

}  // namespace

TEST_CASE("StereoSlam: rigid motion gives ~zero displacements and the camera pose", "[slam]") {
  auto ctx = test::CpuContext();
  auto run = RunRigidScan(ctx, SmallOptions());
  CheckRigidScan(run);
  CHECK(run.frames.back().T_world_camera.DistanceTo(run.frames.front().T_world_camera) > 0.004);  // it did move
}

// The configuration a CUDA context picks by default (native ORB front end, GN/PCG refinement),
// here on the CPU: the oracle of the CUDA run of the same case in tests/cuda.
TEST_CASE("StereoSlam: native ORB and GN/PCG (the CUDA defaults) recover a rigid scan on the CPU", "[slam]") {
  auto ctx = test::CpuContext();
  StereoSlamOptions o = SmallOptions();
  o.features.type = FeatureType::kNativeOrb;
  o.refine.solver = RefineSolver::kGaussNewtonPcg;
  CheckRigidScan(RunRigidScan(ctx, o));
}

// The CPU's exact Gauss-Newton refinement (gn-cholesky) in the pipeline: same scan, same bounds.
TEST_CASE("StereoSlam: GN/Cholesky refinement recovers a rigid scan on the CPU", "[slam]") {
  auto ctx = test::CpuContext();
  StereoSlamOptions o = SmallOptions();
  o.refine.solver = RefineSolver::kGaussNewtonCholesky;
  CheckRigidScan(RunRigidScan(ctx, o), [](std::size_t i, const StereoSlamFrame& f) {
    if (i == 0) return;
    CHECK(f.refine.ran);
    CHECK(f.refine.accepted);
    CHECK(f.refine.solver == "gn-cholesky");
    CHECK(f.refine.final_cost <= f.refine.initial_cost);
  });
}

// Largest error of the predicted camera-frame node positions R_t (x_i0 + d_i) + t_t against the
// truth, over nodes that project well inside the view.
double NodeCameraError(const sim::TissueScene& scene, const StereoSlam& slam, const StereoSlamFrame& r,
                       const io::Frame& f, int margin, int* checked, double* mean = nullptr) {
  const auto& nodes = slam.graph().nodes();
  const SE3 T_cw_gt = f.gt_T_world_camera->inverse();
  const SE3 T_cw = r.T_world_camera.inverse();
  const auto& K = scene.rig().left;
  double worst = 0;
  *checked = 0;
  for (std::size_t k = 0; k < nodes.size(); ++k) {
    const Eigen::Vector3d x0 = nodes[k].cast<double>();
    const Eigen::Vector3d truth = T_cw_gt * scene.DeformedPosition(x0, f.timestamp);
    if (truth.z() <= 0) continue;
    const Eigen::Vector2d uv = K.Project(truth);
    if (uv.x() < margin || uv.y() < margin || uv.x() > K.width - margin || uv.y() > K.height - margin) continue;
    const Eigen::Vector3d est = T_cw * (x0 + r.node_displacements[k].cast<double>());
    worst = std::max(worst, (est - truth).norm());
    if (mean) *mean += (est - truth).norm();
    ++*checked;
  }
  if (mean && *checked) *mean /= *checked;
  return worst;
}

TEST_CASE("StereoSlam: deformation under a static camera keeps the pose at identity", "[slam]") {
  auto ctx = test::CpuContext();
  auto so = SmallScene();
  so.trajectory = sim::Trajectory::kHover;
  so.hover_tremor_m = 0;
  so.heartbeat = true;  // a local pulse: most of the surface stays put
  so.heartbeat_amplitude_m = 0.002;
  so.heartbeat_sigma_m = 0.005;
  so.heartbeat_frequency_hz = 1.5;
  sim::TissueScene scene = sim::TissueScene::Create(ctx, so).value();
  StereoSlam slam = StereoSlam::Create(ctx, scene.rig(), SmallOptions()).value();
  double max_true = 0;
  for (int i = 0; i < 10; ++i) {
    auto f = scene.Render(i).value();
    auto r = slam.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    INFO("frame " << i << " " << ToString(r.status) << " " << r.reason);
    REQUIRE(r.status != TrackingStatus::kLost);
    CHECK(r.T_world_camera.translation().norm() < 2e-4);
    CHECK(r.T_world_camera.AngleTo(SE3()) < 0.2 * M_PI / 180);
    for (const auto& x : slam.graph().nodes())
      max_true = std::max(max_true, (scene.DeformedPosition(x.cast<double>(), f.timestamp) - x.cast<double>()).norm());
    int checked = 0;
    // The pulse (sigma = the 5 mm node spacing) is at the graph's resolution limit: the node at
    // its peak lags by up to ~1.4 mm; the mean over the view stays small.
    double mean = 0;
    CHECK(NodeCameraError(scene, slam, r, f, 40, &checked, &mean) < 2e-3);
    CHECK(mean < 2.5e-4);
    CHECK(checked > 10);
  }
  CHECK(max_true > 1e-3);  // there was deformation to track
}

TEST_CASE("StereoSlam: a rotating camera with deformation keeps displacements right frame after frame", "[slam]") {
  // End to end under rotation (14 degrees) and deformation; EMDQ tracking alone.
  auto ctx = test::CpuContext();
  auto so = SmallScene();
  so.trajectory = sim::Trajectory::kOrbit;
  so.camera_speed_m_per_frame = 0.001;
  so.breathing = true;
  so.breathing_amplitude_m = 0.004;
  so.breathing_frequency_hz = 0.5;
  sim::TissueScene scene = sim::TissueScene::Create(ctx, so).value();
  // EMDQ tracking alone: the displacement update under test, without the refinement re-solving it.
  StereoSlam slam = StereoSlam::Create(ctx, scene.rig(), StereoSlamOptions::ForVariant(SlamVariant::kEmdqOnly, SmallOptions())).value();
  double total_rotation = 0, max_true = 0;
  std::vector<double> worst_per_frame;
  for (int i = 0; i < 16; ++i) {
    auto f = scene.Render(i).value();
    auto r = slam.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    INFO("frame " << i << " " << ToString(r.status) << " " << r.reason);
    REQUIRE(r.status != TrackingStatus::kLost);
    total_rotation = f.gt_T_world_camera->AngleTo(SE3());
    for (const auto& x : slam.graph().nodes())
      max_true = std::max(max_true, (scene.DeformedPosition(x.cast<double>(), f.timestamp) - x.cast<double>()).norm());
    int checked = 0;
    worst_per_frame.push_back(NodeCameraError(scene, slam, r, f, 50, &checked));
    CHECK(checked > 10);
  }
  INFO("rotation " << total_rotation * 180 / M_PI << " deg, deformation up to " << max_true * 1e3 << " mm");
  CHECK(total_rotation > 5 * M_PI / 180);
  CHECK(max_true > 1.5e-3);
  // Measured (GT depth, 320 x 240): worst node 0.4 mm at frame 1 growing to ~1.5 mm at frame 15
  // while the breathing deformation grows from 0 to 2 mm; the exact update itself is checked in
  // test_tracking_update.cpp. Bound: below the deformation itself and below 2 mm.
  for (double w : worst_per_frame) CHECK(w < 2e-3);
  CHECK(worst_per_frame.back() < max_true);
}

TEST_CASE("StereoSlam: bad input is an error or a lost frame with a reason, never a crash", "[slam]") {
  auto ctx = test::CpuContext();
  auto so = SmallScene();
  sim::TissueScene scene = sim::TissueScene::Create(ctx, so).value();
  StereoSlam slam = StereoSlam::Create(ctx, scene.rig(), SmallOptions()).value();
  auto f0 = scene.Render(0).value();
  // Errors: empty, wrong size, wrong type, non-finite timestamp.
  CHECK(slam.Process(cv::Mat(), f0.right, 0).status().code() == StatusCode::kInvalidArgument);
  CHECK(slam.Process(f0.left, cv::Mat(), 0).status().message().find("right") != std::string::npos);
  cv::Mat small;
  cv::resize(f0.left, small, cv::Size(160, 120));
  CHECK(slam.Process(small, small, 0).status().code() == StatusCode::kInvalidArgument);
  cv::Mat f32;
  f0.left.convertTo(f32, CV_32FC3);
  CHECK(slam.Process(f32, f32, 0).status().code() == StatusCode::kInvalidArgument);
  CHECK(slam.ProcessDepth(f0.left, f0.gt_depth, std::nan("")).status().code() == StatusCode::kInvalidArgument);
  CHECK(slam.ProcessDepth(f0.left, cv::Mat(240, 320, CV_16UC1), 0).status().code() == StatusCode::kInvalidArgument);
  CHECK(!slam.initialised());  // errors left the state alone

  // No depth at all: lost with a reason, template not initialised.
  auto r = slam.ProcessDepth(f0.left, cv::Mat::zeros(240, 320, CV_32FC1), 0).value();
  CHECK(r.status == TrackingStatus::kLost);
  CHECK(r.reason.find("depth") != std::string::npos);
  CHECK(!slam.initialised());
  // Initialise, then a frame with no depth, a textureless frame (no matches) and a noise frame.
  REQUIRE(slam.ProcessDepth(f0.left, f0.gt_depth, 0).value().status == TrackingStatus::kOk);
  auto f1 = scene.Render(1).value();
  r = slam.ProcessDepth(f1.left, cv::Mat::zeros(240, 320, CV_32FC1), f1.timestamp).value();
  CHECK(r.status == TrackingStatus::kLost);
  CHECK(r.reason.find("depth missing") != std::string::npos);
  cv::Mat flat(240, 320, CV_8UC3, cv::Scalar(90, 90, 150));
  r = slam.ProcessDepth(flat, f1.gt_depth, f1.timestamp).value();
  CHECK(r.status == TrackingStatus::kLost);
  CHECK(r.reason.find("too few matches") != std::string::npos);
  cv::Mat noise(240, 320, CV_8UC3);
  cv::randu(noise, 0, 255);
  r = slam.ProcessDepth(noise, f1.gt_depth, f1.timestamp).value();
  CHECK(r.status == TrackingStatus::kLost);
  CHECK(!r.reason.empty());
  CHECK(r.T_world_camera.DistanceTo(SE3()) < 1e-9);  // the last good pose, not garbage
  // Relocalisation: the next good frame is placed again in the same world frame.
  auto f2 = scene.Render(2).value();
  r = slam.ProcessDepth(f2.left, f2.gt_depth, f2.timestamp).value();
  CHECK(r.status != TrackingStatus::kLost);
  CHECK(r.T_world_camera.DistanceTo(*f2.gt_T_world_camera) < 3e-4);
}

TEST_CASE("StereoSlamOptions validation names the field; variants differ by one switch", "[slam]") {
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.refine.max_iterations = 0;
  CHECK(o.Validate().message().find("StereoSlamOptions.refine.max_iterations") != std::string::npos);
  o = StereoSlamOptions::Default();
  o.tracking.min_matches = 3;
  CHECK(o.Validate().message().find("min_matches") != std::string::npos);
  o = StereoSlamOptions::Default();
  o.emdq_tracking = o.refinement = false;
  CHECK(!o.Validate().ok());
  const auto full = StereoSlamOptions::ForVariant(SlamVariant::kFull);
  const auto eo = StereoSlamOptions::ForVariant(SlamVariant::kEmdqOnly);
  const auto ro = StereoSlamOptions::ForVariant(SlamVariant::kRefineOnly);
  CHECK(full.variant() == SlamVariant::kFull);
  CHECK(eo.variant() == SlamVariant::kEmdqOnly);
  CHECK(ro.variant() == SlamVariant::kRefineOnly);
  CHECK((eo.emdq_tracking == full.emdq_tracking && eo.refinement != full.refinement));
  CHECK((ro.refinement == full.refinement && ro.emdq_tracking != full.emdq_tracking));
  CHECK(ParseSlamVariant("emdq-only").value() == SlamVariant::kEmdqOnly);
  CHECK(!ParseSlamVariant("fast").ok());
  auto ctx = test::CpuContext();
  // The refinement solver: auto by default, GN/Cholesky on the CPU backend; explicit choices are kept.
  CHECK(full.refine.solver == RefineSolver::kAuto);
  CHECK(ResolveRefineSolver(RefineSolver::kAuto, ctx) == RefineSolver::kGaussNewtonCholesky);
  CHECK(ResolveRefineSolver(RefineSolver::kCeresEigenSparse, ctx) == RefineSolver::kCeresEigenSparse);
  CHECK(ResolveRefineSolver(RefineSolver::kGaussNewtonPcg, ctx) == RefineSolver::kGaussNewtonPcg);
  CHECK(ResolveRefineSolver(RefineSolver::kCeresCgnr, ctx) == RefineSolver::kCeresCgnr);
  CHECK(ParseRefineSolver("auto").value() == RefineSolver::kAuto);
  CHECK(ParseRefineSolver(ToString(RefineSolver::kCeresSuiteSparse)).value() == RefineSolver::kCeresSuiteSparse);
  const auto bad_solver = ParseRefineSolver("lu");
  CHECK(bad_solver.status().code() == StatusCode::kInvalidArgument);
  CHECK(bad_solver.status().message().find("gn-pcg") != std::string::npos);
  StereoRig bad;
  CHECK(!StereoSlam::Create(ctx, bad).ok());
}

TEST_CASE("StereoSlam on stereo depth: full tracking error small on a short breathing sequence", "[slam]") {
  auto ctx = test::CpuContext();
  auto so = SmallScene();
  so.breathing = true;
  sim::TissueScene scene = sim::TissueScene::Create(ctx, so).value();
  StereoSlam slam = StereoSlam::Create(ctx, scene.rig(), SmallOptions()).value();
  SlamEvaluator ev = SlamEvaluator::Create(scene.rig().left).value();
  for (int i = 0; i < 6; ++i) {
    auto f = scene.Render(i).value();
    auto r = slam.Process(f.left, f.right, f.timestamp).value();
    CHECK(r.status != TrackingStatus::kLost);
    REQUIRE(ev.AddFrame(slam, r, f).ok());
    CHECK(r.timings.front().stage == "stereo");
  }
  const auto e = ev.PointErrors();
  CHECK(e.samples > 1000);
  // 320 x 240 at f = 250 px: one pixel of disparity is ~2.4 mm of depth at 55 mm; the template
  // comes from one stereo frame, so the error is the stereo error, well below that.
  CHECK(e.mean_mm < 1.5);
  REQUIRE(ev.AteMm().has_value());
  CHECK(*ev.AteMm() < 1.5);
  // The mosaic's points (depth fused over frames) are evaluated too, and are not worse.
  const auto me = ev.MosaicPointErrors();
  CHECK(me.samples > 1000);
  CHECK(me.mean_mm < e.mean_mm * 1.1);
}

TEST_CASE("PointToSurfaceError measures known offsets and rejects bad input", "[slam]") {
  std::vector<Eigen::Vector3f> surface, pts;
  for (int y = 0; y <= 100; ++y)
    for (int x = 0; x <= 100; ++x) surface.emplace_back(x * 1e-4f, y * 1e-4f, 0.05f);  // 0.1 mm grid, 10 mm square
  for (int i = 0; i < 50; ++i) pts.emplace_back(0.002f + i * 1e-4f, 0.005f, 0.05f + 3e-4f);  // 0.3 mm above
  pts.emplace_back(0.005f, 0.005f, 0.07f);                                                  // 20 mm away
  auto e = PointToSurfaceError(pts, surface);
  REQUIRE(e.ok());
  CHECK(e->points == 50);
  CHECK(e->beyond == 1);
  CHECK(e->mean_mm == Catch::Detail::Approx(0.3).epsilon(1e-3));
  CHECK(e->p95_mm == Catch::Detail::Approx(0.3).epsilon(1e-3));
  CHECK(!PointToSurfaceError(pts, {}).ok());
  CHECK(!PointToSurfaceError(pts, surface, 0).ok());
  pts[3].x() = std::nanf("");
  CHECK(PointToSurfaceError(pts, surface).status().message().find("point 3") != std::string::npos);
}
