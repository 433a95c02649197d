// nrslam_bench --suite relocalise: what a frame that the last tracked frame cannot place costs
// StereoSlam (SlamTrackingOptions::relocalisation_*), on a rendered 640 x 480 tissue sequence
// (breathing, stadium scan at 1.2 mm per frame, camera 40 mm from the surface): frames 0..25 are
// tracked (the first pass, 30 mm), then frame 73 comes, about 3 mm from frame 0 and 30 mm from
// frame 25 (the camera was not seen in between).
//   relocalised_frame       process() of frame 73 with the default 8 keyframes: placed on a keyframe;
//   lost_frame_no_keyframes the same frame with relocalisation_keyframes = 0: lost;
//   lost_frame_keyframes    a frame of noise given with the true depth of frame 73 (ProcessDepth:
//                           features and depth, no consistent motion) with the keyframes: lost
//                           after matching every keyframe (the cost of each frame while the view
//                           stays lost; no stereo stage).
// Stereo is included in process() (the stages after it are what differs). Each repetition builds
// the state again (the frame commits itself when placed), so repetitions are few.
#include <algorithm>
#include <chrono>
#include <opencv2/core.hpp>

#include "bench.hpp"
#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/stereo_slam.hpp"

namespace {

using namespace nrslam;
using namespace nrslam::bench;

void Run(const SuiteEnv& env, Reporter& reporter) {
  const int repeats = env.quick ? 2 : 5;
  for (const Context& ctx : env.contexts) {
    auto cpu = Context::Cpu(ctx.num_threads());
    sim::TissueSceneOptions so;  // 640 x 480, breathing
    so.camera_distance_m = 0.04;
    so.camera_speed_m_per_frame = 0.0012;
    auto scene = Check(sim::TissueScene::Create(cpu, so), "TissueScene::Create");
    std::vector<io::Frame> pass;
    for (int i = 0; i <= 25; ++i) pass.push_back(Check(scene.Render(i), "Render"));
    const io::Frame jump = Check(scene.Render(73), "Render");
    cv::Mat noise(jump.left.size(), jump.left.type());
    cv::theRNG().state = 7;
    cv::randu(noise, 0, 255);

    struct Case {
      const char* name;
      int keyframes;
      bool noise;
    };
    for (const Case c : {Case{"relocalised_frame", 8, false}, Case{"lost_frame_no_keyframes", 0, false},
                         Case{"lost_frame_keyframes", 8, true}}) {
      StereoSlamOptions opt = StereoSlamOptions::Default();
      if (ctx.is_cuda()) opt.features.type = FeatureType::kNativeOrb;
      opt.mosaic_enabled = false;
      opt.tracking.relocalisation_keyframes = c.keyframes;
      std::vector<double> total, reloc;
      StereoSlamFrame last;
      double pose_error_mm = 0, pass_end_error_mm = 0;
      int keyframes = 0;
      for (int rep = 0; rep < repeats; ++rep) {
        auto slam = Check(StereoSlam::Create(ctx, scene.rig(), opt), "StereoSlam::Create");
        StereoSlamFrame end;
        for (const auto& f : pass) end = Check(slam.Process(f.left, f.right, f.timestamp), "Process");
        pass_end_error_mm = end.T_world_camera.DistanceTo(*pass.back().gt_T_world_camera) * 1e3;
        keyframes = static_cast<int>(slam.keyframe_indices().size());
        const auto t0 = std::chrono::steady_clock::now();
        last = c.noise ? Check(slam.ProcessDepth(noise, jump.gt_depth, jump.timestamp), "ProcessDepth")
                       : Check(slam.Process(jump.left, jump.right, jump.timestamp), "Process");
        ctx.Synchronize();
        total.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
        double r = 0;
        for (const auto& s : last.timings)
          if (s.stage == "relocalise") r = s.ms;
        reloc.push_back(r);
        pose_error_mm = last.T_world_camera.DistanceTo(*jump.gt_T_world_camera) * 1e3;
      }
      std::sort(reloc.begin(), reloc.end());
      Record rec;
      rec.suite = "relocalise";
      rec.case_name = c.name;
      // A CUDA record only when every stage of the frame ran on the GPU (the relocalise stage's
      // matching follows the features' backend; its time is booked as a host stage).
      bool all_cuda = ctx.is_cuda();
      for (const auto& s : last.timings) all_cuda = all_cuda && s.backend == BackendKind::kCuda;
      rec.backend = all_cuda ? "cuda" : "cpu";
      rec.device = all_cuda ? ctx.device_name() : cpu.device_name();
      rec.items = 1;
      rec.samples_ms = std::move(total);
      rec.Metric("context", std::string(ToString(ctx.backend())));
      rec.Metric("status", std::string(ToString(last.status)));
      rec.Metric("relocalised", last.relocalised ? 1.0 : 0.0);
      rec.Metric("reference_index", static_cast<double>(last.reference_index));
      rec.Metric("keyframes", static_cast<double>(keyframes));
      rec.Metric("keyframes_tried", static_cast<double>(last.keyframes_tried));
      rec.Metric("relocalise_stage_ms", reloc[reloc.size() / 2]);
      rec.Metric("pose_error_mm", pose_error_mm);                  // of the measured frame
      rec.Metric("pass_end_pose_error_mm", pass_end_error_mm);     // of frame 25, tracked frame to frame
      reporter.Add(std::move(rec));
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("relocalise",
                   "StereoSlam frames the last tracked frame cannot place: relocalised on a keyframe, or lost", Run);
