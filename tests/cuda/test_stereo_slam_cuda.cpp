// CPU vs CUDA StereoSlam on identical inputs (GT depth, so the stereo stage is not involved): the
// CUDA context runs the graph, EMDQ (R1P scoring, EM, field) on the device; the poses must agree
// within 0.05 mm and 0.02 degrees, node displacements within 0.05 mm, frame after frame. Then the
// CUDA defaults (native ORB features and GN/PCG refinement on the device) against the scene's GT.
#include <catch2/catch.hpp>

#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/stereo_slam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

TEST_CASE("stereo slam cuda matches cpu on a rendered sequence", "[cuda][slam]") {
  auto cpu = test::CpuContext();
  auto gpu = test::CudaContext();
  sim::TissueSceneOptions so;
  so.width = 320;
  so.height = 240;
  so.focal_px = 250;
  sim::TissueScene scene = sim::TissueScene::Create(cpu, so).value();
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.stereo.max_disparity = 64;
  // The same refinement solver on both (kAuto would pick Ceres on the CPU and GN/PCG on CUDA; the
  // two solvers are compared on equal problems in test_gn_solver_cuda.cpp).
  o.refine.solver = RefineSolver::kCeresEigenSparse;
  o.features.cuda_type.reset();  // the same host features on both (CUDA's native ORB: below)
  StereoSlam a = StereoSlam::Create(cpu, scene.rig(), o).value();
  StereoSlam b = StereoSlam::Create(gpu, scene.rig(), o).value();
  for (int i = 0; i < 8; ++i) {
    auto f = scene.Render(i).value();
    auto ra = a.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    auto rb = b.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    INFO("frame " << i);
    CHECK(ra.status == rb.status);
    CHECK(ra.T_world_camera.DistanceTo(rb.T_world_camera) < 5e-5);
    CHECK(ra.T_world_camera.AngleTo(rb.T_world_camera) < 0.02 * M_PI / 180);
    REQUIRE(ra.node_displacements.size() == rb.node_displacements.size());
    double worst = 0;
    for (std::size_t k = 0; k < ra.node_displacements.size(); ++k)
      worst = std::max(worst, static_cast<double>((ra.node_displacements[k] - rb.node_displacements[k]).norm()));
    CHECK(worst < 5e-5);
    bool emdq_on_device = false;
    for (const auto& s : rb.timings) emdq_on_device = emdq_on_device || (s.stage == "emdq" && s.backend == BackendKind::kCuda);
    if (i > 0) CHECK(emdq_on_device);
  }
}

TEST_CASE("stereo slam cuda defaults: features and refinement on the device recover a rigid scan", "[cuda][slam]") {
  // The case and bounds of the CPU run of this configuration (native ORB, GN/PCG) in
  // tests/slam/test_stereo_slam.cpp.
  auto cpu = test::CpuContext();
  auto gpu = test::CudaContext();
  sim::TissueSceneOptions so;
  so.width = 320;
  so.height = 240;
  so.focal_px = 250;
  so.noise_sigma = 1.0;
  so.breathing = false;
  so.trajectory = sim::Trajectory::kScan;
  so.camera_speed_m_per_frame = 0.0006;
  sim::TissueScene scene = sim::TissueScene::Create(cpu, so).value();
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.stereo.max_disparity = 64;
  o.templ.stride = 6;
  o.templ.cell_px = 6;
  StereoSlam b = StereoSlam::Create(gpu, scene.rig(), o).value();
  for (int i = 0; i < 10; ++i) {
    auto f = scene.Render(i).value();
    auto rb = b.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    INFO("frame " << i << ": " << rb.reason);
    CHECK(rb.status == TrackingStatus::kOk);
    REQUIRE(f.gt_T_world_camera.has_value());
    CHECK(rb.T_world_camera.DistanceTo(*f.gt_T_world_camera) < 3e-4);
    CHECK(rb.T_world_camera.AngleTo(*f.gt_T_world_camera) < 0.3 * M_PI / 180);
    bool features_on_device = false, refine_on_device = false;
    for (const auto& s : rb.timings) {
      features_on_device = features_on_device || (s.stage == "features" && s.backend == BackendKind::kCuda);
      refine_on_device = refine_on_device || (s.stage == "refine" && s.backend == BackendKind::kCuda);
    }
    if (i > 0) {
      CHECK(features_on_device);
      CHECK(refine_on_device);
    }
  }
}

TEST_CASE("stereo slam cuda relocalises on a keyframe after a jump, as the CPU does", "[cuda][slam]") {
  // The case of tests/slam/test_stereo_slam_relocalise.cpp (test::RelocalisationScan): frames
  // 0..25, then 73 (3 mm from frame 0, 30 mm from frame 25). Host ORB on both contexts (native ORB
  // finds few corners on this magnified texture).
  auto cpu = test::CpuContext();
  auto gpu = test::CudaContext();
  sim::TissueScene scene = sim::TissueScene::Create(cpu, test::RelocalisationScan()).value();
  StereoSlamOptions o = test::RelocalisationOptions(8);
  o.features.cuda_type.reset();
  o.refine.solver = RefineSolver::kCeresEigenSparse;  // the same solver on both (as the first case)
  StereoSlam a = StereoSlam::Create(cpu, scene.rig(), o).value();
  StereoSlam b = StereoSlam::Create(gpu, scene.rig(), o).value();
  std::vector<int> order;
  for (int i = 0; i <= 25; ++i) order.push_back(i);
  order.push_back(73);
  order.push_back(74);
  for (const int i : order) {
    auto f = scene.Render(i).value();
    auto ra = a.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    auto rb = b.ProcessDepth(f.left, f.gt_depth, f.timestamp).value();
    INFO("frame " << i << ": cpu " << ToString(ra.status) << " " << ra.reason << "; cuda " << ToString(rb.status) << " "
                  << rb.reason);
    CHECK(rb.status != TrackingStatus::kLost);
    CHECK(ra.status == rb.status);
    CHECK(ra.relocalised == rb.relocalised);
    CHECK(ra.reference_index == rb.reference_index);
    CHECK(rb.relocalised == (i == 73));
    CHECK(ra.T_world_camera.DistanceTo(rb.T_world_camera) < 1e-4);
    CHECK(rb.T_world_camera.DistanceTo(*f.gt_T_world_camera) < 2e-3);
  }
  CHECK(a.keyframe_indices() == b.keyframe_indices());
}
