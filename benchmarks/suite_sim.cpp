// sim suite: time to render one frame of the stereo tissue scene (both views, all GT) and of the
// RGB-D casting scene. The renderer runs on the CPU, so only the CPU context is measured.
#include "bench.hpp"
#include "nrslam/sim/casting_scene.hpp"
#include "nrslam/sim/tissue_scene.hpp"

namespace nrslam::bench {
namespace {

void Run(const SuiteEnv& env, Reporter& reporter) {
  const Context* cpu = nullptr;
  for (const auto& c : env.contexts)
    if (c.backend() == BackendKind::kCpu) cpu = &c;
  if (!cpu) return;
  const Context& ctx = *cpu;
  const int repeats = env.quick ? 3 : 10;
  {
    sim::TissueSceneOptions o;
    o.heartbeat = o.tool = true;
    if (env.quick) {
      o.width = 320;
      o.height = 240;
      o.focal_px = 250;
    }
    auto scene = Check(sim::TissueScene::Create(ctx, o), "TissueScene::Create");
    int frame = 0;
    double highlights = 0;
    Record r;
    r.suite = "sim";
    r.case_name = "tissue_stereo_frame_" + std::to_string(o.width) + "x" + std::to_string(o.height);
    r.backend = "cpu";
    r.device = ctx.device_name();
    r.items = 2.0 * o.width * o.height;  // pixels of both views
    r.samples_ms = TimeRepeated(ctx, 1, repeats, [&] {
      sim::RenderStats st;
      Check(scene.Render(frame++, &st), "TissueScene::Render");
      highlights = st.highlight_fraction;
    });
    r.Metric("highlight_fraction", highlights);
    reporter.Add(r);
  }
  {
    sim::CastingSceneOptions o;
    if (env.quick) {
      o.width = 320;
      o.height = 240;
      o.focal_px = 262.5;
    }
    auto scene = Check(sim::CastingScene::Create(ctx, o, 299), "CastingScene::Create");
    int frame = 100;
    Record r;
    r.suite = "sim";
    r.case_name = "casting_rgbd_frame_" + std::to_string(o.width) + "x" + std::to_string(o.height);
    r.backend = "cpu";
    r.device = ctx.device_name();
    r.items = static_cast<double>(o.width) * o.height;
    r.samples_ms = TimeRepeated(ctx, 1, repeats, [&] { Check(scene.Render(frame++), "CastingScene::Render"); });
    reporter.Add(r);
  }
}

}  // namespace
}  // namespace nrslam::bench

NRSLAM_BENCH_SUITE("sim", "synthetic scene rendering: stereo tissue and RGB-D casting frames (CPU)", nrslam::bench::Run);
