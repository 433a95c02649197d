// nrslam_bench --suite tracking: the per-frame tracking stages of StereoSlam (features, lifting,
// EMDQ, node field + rigid split, refinement) on a rendered 640 x 480 tissue pair with ground-truth
// depth (the stereo stage is the stereo suite's), at the size of the target: 500 matches and
// ~300 nodes, on every backend, and the refinement with each linear solver. Every backend gets the
// same matches: OpenCV's ORB on the host (FeatureMatcherOptions::cuda_type unset; the CUDA native
// ORB finds fewer matches on this pair, and the features suite measures it), 3000 features per
// image so that the 500-match cap is reached, and a node spacing of 4.4 mm for ~300 nodes (the
// default 5 mm gives ~235). tracking_plus_refine = lift + emdq +
// tracking + refine (features excluded: they are the features suite's; the template's depth fusion,
// growth and the mosaic too: they map, they do not track). tracking_plus_refine_plus_fusion adds the
// depth fusion stage (the definition of the records before 2026-12-16, which counted it).
#include <algorithm>
#include <map>

#include "bench.hpp"
#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/stereo_slam.hpp"

namespace {

using namespace nrslam;
using namespace nrslam::bench;

constexpr double kNodeSpacing = 0.0044;  // metres: ~300 nodes on this pair

void Run(const SuiteEnv& env, Reporter& reporter) {
  auto cpu = Context::Cpu();
  sim::TissueSceneOptions so;  // 640 x 480, breathing, scanning camera
  auto scene = Check(sim::TissueScene::Create(cpu, so), "TissueScene::Create");
  const io::Frame f0 = Check(scene.Render(0), "Render");
  const io::Frame f1 = Check(scene.Render(2), "Render");  // two frames apart: a realistic step
  const int repeats = env.quick ? 3 : 9;
  for (const Context& ctx : env.contexts) {
    const RefineSolver def = StereoSlamOptions::Default().refine.solver;
    std::vector<RefineSolver> solvers{def};
    if (!env.quick)
      for (RefineSolver s : {RefineSolver::kCeresCgnr, RefineSolver::kCeresEigenSparse, RefineSolver::kCeresSuiteSparse,
                             RefineSolver::kGaussNewtonPcg, RefineSolver::kGaussNewtonCholesky})
        if (s != ResolveRefineSolver(def, ctx) &&  // the default ran already
            !(s == RefineSolver::kGaussNewtonCholesky && ctx.backend() != BackendKind::kCpu))  // CPU only
          solvers.push_back(s);
    for (RefineSolver solver : solvers) {
      StereoSlamOptions o = StereoSlamOptions::Default();
      o.refine.solver = solver;
      o.mosaic_enabled = false;  // the mosaic suite measures it
      o.features.cuda_type.reset();  // the same host features on every backend
      o.features.max_features = 3000;
      o.graph.node_spacing = kNodeSpacing;
      std::map<std::string, std::vector<double>> stage;
      std::map<std::string, BackendKind> stage_backend;
      std::vector<double> total, total_fusion, prepare, solve;
      StereoSlamFrame last;
      for (int rep = 0; rep < repeats + 1; ++rep) {
        auto slam = Check(StereoSlam::Create(ctx, scene.rig(), o), "StereoSlam::Create");
        Check(slam.ProcessDepth(f0.left, f0.gt_depth, f0.timestamp), "ProcessDepth");
        last = Check(slam.ProcessDepth(f1.left, f1.gt_depth, f1.timestamp), "ProcessDepth");
        if (last.status == TrackingStatus::kLost) Check(InternalError("tracking lost: " + last.reason), "tracking");
        if (rep == 0) continue;  // warm-up
        double t = 0, fusion = 0;
        for (const auto& s : last.timings) {
          if (s.stage == "template" || s.stage == "mosaic") continue;  // growth and mapping, not tracking
          stage[s.stage].push_back(s.ms);
          stage_backend[s.stage] = s.backend;
          if (s.stage == "fusion")
            fusion += s.ms;  // the template's depth fusion: mapping
          else if (s.stage != "features")
            t += s.ms;  // the target's "tracking + refinement": lift, emdq, tracking, refine
        }
        total.push_back(t);
        total_fusion.push_back(t + fusion);
        prepare.push_back(last.refine.prepare_ms);
        solve.push_back(last.refine.solve_ms);
      }
      const std::string sname(ToString(ResolveRefineSolver(solver, ctx)));
      auto add = [&](const std::string& name, std::vector<double> samples, BackendKind b) {
        Record r;
        r.suite = "tracking";
        r.case_name = name;
        r.backend = b == BackendKind::kCuda ? "cuda" : "cpu";
        r.device = b == BackendKind::kCuda ? ctx.device_name() : Context::Cpu(ctx.num_threads()).device_name();
        r.items = static_cast<double>(last.matches.size());
        r.samples_ms = std::move(samples);
        r.Metric("matches", static_cast<double>(last.matches.size()));
        r.Metric("inliers", static_cast<double>(last.num_inliers));
        r.Metric("nodes", static_cast<double>(last.num_nodes));
        r.Metric("solver", sname);
        r.Metric("context", std::string(ToString(ctx.backend())));
        r.Metric("refine_iterations", static_cast<double>(last.refine.iterations));
        r.Metric("node_spacing_m", kNodeSpacing);
        r.Metric("features", std::string("orb (host)"));
        if (name == "stage_refine" || name.rfind("refine_", 0) == 0) {  // medians of the repeats
          auto med = [](std::vector<double> v) {
            std::sort(v.begin(), v.end());
            return v.empty() ? 0.0 : v[v.size() / 2];
          };
          r.Metric("prepare_ms", med(prepare));
          r.Metric("solve_ms", med(solve));
        }
        reporter.Add(std::move(r));
      };
      if (solver == def) {
        for (auto& [name, v] : stage) add("stage_" + name, v, stage_backend[name]);
        // The frame is a CPU frame while any stage runs on the host.
        bool all_device = true;
        for (auto& [name, b] : stage_backend)
          if (name != "features" && name != "fusion") all_device = all_device && b == BackendKind::kCuda;
        add("tracking_plus_refine", total, all_device ? BackendKind::kCuda : BackendKind::kCpu);
        add("tracking_plus_refine_plus_fusion", total_fusion, BackendKind::kCpu);  // fusion runs on the host
      } else {
        add("refine_" + sname, stage["refine"], stage_backend["refine"]);
      }
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("tracking", "StereoSlam tracking stages (500 matches, ~300 nodes) and refinement solvers", Run);
