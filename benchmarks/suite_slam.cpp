// nrslam_bench --suite slam: StereoSlam end to end on a rendered 640 x 480 tissue sequence (stereo
// from the pair, ORB 1500 features / 500 matches, EMDQ, refinement, mosaic), per stage and total
// process() time, on every backend; and the surface error of the final mosaic against the
// renderer's canonical surface (gt/canonical_surface.ply's points): distance of each mosaic point
// to the nearest GT surface point.
#include <cmath>
#include <limits>
#include <map>
#include <unordered_map>

#include "bench.hpp"
#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/evaluation.hpp"
#include "nrslam/slam/stereo_slam.hpp"

namespace {

using namespace nrslam;
using namespace nrslam::bench;

void Run(const SuiteEnv& env, Reporter& reporter) {
  const int frames = env.quick ? 10 : 40;
  for (const Context& ctx : env.contexts) {
    auto cpu = Context::Cpu(ctx.num_threads());
    sim::TissueSceneOptions so;  // 640 x 480, breathing, scanning camera
    auto scene = Check(sim::TissueScene::Create(cpu, so), "TissueScene::Create");
    std::vector<io::Frame> seq;
    for (int i = 0; i < frames; ++i) seq.push_back(Check(scene.Render(i), "Render"));
    // The CUDA run uses the native ORB front end, which runs on the GPU; the CPU run OpenCV's ORB
    // (the faster of the two on a CPU, docs/features.md).
    StereoSlamOptions opt = StereoSlamOptions::Default();
    if (ctx.is_cuda()) opt.features.type = FeatureType::kNativeOrb;
    auto slam = Check(StereoSlam::Create(ctx, scene.rig(), opt), "StereoSlam::Create");
    std::map<std::string, std::vector<double>> stage;
    std::map<std::string, BackendKind> stage_backend;
    std::vector<double> total;
    int lost = 0;
    for (const auto& f : seq) {
      const auto t0 = std::chrono::steady_clock::now();
      auto r = Check(slam.Process(f.left, f.right, f.timestamp), "Process");
      const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
      lost += r.status == TrackingStatus::kLost;
      if (r.index == 0) continue;  // initialisation
      total.push_back(ms);
      for (const auto& s : r.timings) {
        stage[s.stage].push_back(s.ms);
        stage_backend[s.stage] = s.backend;
      }
    }
    // Surface error of the mosaic's canonical points against the seen true surface.
    const PointCloud gt = scene.CanonicalSurface();
    const TemplateMap* m = slam.mosaic();
    SurfaceErrorStats se;
    if (m) se = Check(PointToSurfaceError(Check(m->ToPointCloud(), "ToPointCloud").positions, gt.positions), "PointToSurfaceError");
    const std::size_t mosaic_points = m ? m->size() : 0;
    auto add = [&](const std::string& name, std::vector<double> samples, BackendKind b) {
      Record r;
      r.suite = "slam";
      r.case_name = name;
      r.backend = b == BackendKind::kCuda ? "cuda" : "cpu";
      r.device = b == BackendKind::kCuda ? ctx.device_name() : cpu.device_name();
      r.items = 640.0 * 480.0;
      r.samples_ms = std::move(samples);
      r.Metric("context", std::string(ToString(ctx.backend())));
      r.Metric("features", std::string(ToString(opt.features.type)));
      r.Metric("frames", static_cast<double>(frames));
      r.Metric("lost", static_cast<double>(lost));
      r.Metric("mosaic_points", static_cast<double>(mosaic_points));
      r.Metric("surface_error_mean_mm", se.mean_mm);
      r.Metric("surface_error_median_mm", se.median_mm);
      r.Metric("surface_error_p95_mm", se.p95_mm);
      r.Metric("surface_points_beyond_5mm", static_cast<double>(se.beyond));
      reporter.Add(std::move(r));
    };
    for (auto& [name, v] : stage) add("stage_" + name, v, stage_backend[name]);
    // process() counts as a CUDA frame only when every stage ran on the GPU.
    BackendKind all = ctx.backend();
    for (const auto& [name, b] : stage_backend)
      if (b != BackendKind::kCuda) all = BackendKind::kCpu;
    add("process_total", total, all);
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("slam", "StereoSlam end to end at 640 x 480 (per stage, process() total) and mosaic surface error", Run);
