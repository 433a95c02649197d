// Suite "volumetric" (second file, same suite name: `--suite volumetric` runs both): one full
// VolumetricFusion::Process per repetition on the 640 x 480 casting scene (depth + colour +
// thermal), on every requested backend. The volume is created from the first frame (auto bounds,
// 1.5 mm voxels); 21 frames are processed before timing (the keyframe ring is full; --quick: 2). Presets:
// "default" (kAuto: Ceres on the CPU, GN/PCG on CUDA) and "fast" (GN/PCG everywhere, 30k samples,
// K = 3 keyframes). Per-stage medians are metrics, with the backend each stage ran on.
#include <sys/resource.h>

#include <algorithm>
#include <map>

#include "bench.hpp"

namespace nrslam::bench {
namespace {

// CPU time of this process (all threads), ms: on a loaded machine wall time overstates the cost.
double ProcessCpuMs() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return (u.ru_utime.tv_sec + u.ru_stime.tv_sec) * 1e3 + (u.ru_utime.tv_usec + u.ru_stime.tv_usec) * 1e-3;
}

double MedianOf(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

void RunFusion(const SuiteEnv& env, Reporter& rep) {
  const Context host = Context::Cpu();
  sim::CastingSceneOptions so;  // 640 x 480
  const int last = 150;
  const int repeats = env.quick ? 2 : 5;
  // Warm-up until the keyframe ring is full (K = 5 keyframes, one every 5 frames: frame 20), so the
  // anchors stage costs what it costs in steady state; --quick: 2 frames (ring of 1).
  const int warm = env.quick ? 2 : 21;
  const int nframes = warm + repeats + 1;
  auto scene = Check(sim::CastingScene::Create(host, so, last), "casting scene");
  std::vector<FusionFrame> frames;
  SE3 T0;
  for (int f = last - nframes + 1; f <= last; ++f) {
    auto fr = Check(scene.Render(f), "render");
    if (frames.empty()) T0 = *fr.gt_T_world_camera;
    FusionFrame o;
    o.depth = fr.depth;
    o.color = fr.color;
    o.thermal = fr.thermal;
    o.timestamp = fr.timestamp;
    frames.push_back(o);
  }
  for (const Context& ctx : env.contexts) {
    for (const char* preset : {"default", "fast"}) {
      const bool fast = std::string(preset) == "fast";
      VolumetricFusionOptions opt = fast ? VolumetricFusionOptions::Fast() : VolumetricFusionOptions::Default();
      auto fusion = Check(VolumetricFusion::Create(ctx, scene.intrinsics(), opt, T0), "fusion");
      std::size_t k = 0;
      for (; k < static_cast<std::size_t>(warm); ++k) Check(fusion.Process(frames[k]), "process (warm-up)");
      std::map<std::string, std::vector<double>> stage;
      std::map<std::string, std::string> stage_backend;
      FusionFrameResult lastr;
      std::vector<double> cpu_ms;
      auto samples = TimeRepeated(ctx, 0, repeats, [&] {
        const double c0 = ProcessCpuMs();
        lastr = Check(fusion.Process(frames[k++ % frames.size()]), "process");
        cpu_ms.push_back(ProcessCpuMs() - c0);
        for (const auto& s : lastr.timings) {
          stage[s.stage].push_back(s.ms);
          stage_backend[s.stage] = std::string(ToString(s.backend));
        }
      });
      Record r;
      r.suite = "volumetric";
      r.case_name = std::string("fusion_frame_640x480_") + preset;
      r.backend = std::string(ToString(ctx.backend()));
      r.device = ctx.device_name();
      r.items = 640.0 * 480.0;
      r.samples_ms = samples;
      const auto& vo = fusion.volume().options();
      r.Metric("cpu_ms_median", MedianOf(cpu_ms));
      r.Metric("threads", static_cast<double>(ctx.num_threads()));
      r.Metric("voxels", static_cast<double>(vo.num_voxels()));
      r.Metric("voxel_mm", vo.voxel_size * 1e3);
      r.Metric("samples", static_cast<double>(lastr.samples));
      r.Metric("nodes", static_cast<double>(lastr.nodes));
      r.Metric("anchors", static_cast<double>(lastr.anchors));
      r.Metric("warmup_frames", static_cast<double>(warm));
      r.Metric("solver", lastr.solve.method);
      r.Metric("solve_iterations", static_cast<double>(lastr.optimisation_steps));
      for (const auto& [name, v] : stage) {
        r.Metric("ms_" + name, MedianOf(v));
        r.Metric("backend_" + name, stage_backend[name]);
      }
      rep.Add(std::move(r));
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("volumetric", "VolumetricFusion: one full Process() of a 640x480 casting frame (default, fast)",
                   RunFusion);

}  // namespace nrslam::bench
