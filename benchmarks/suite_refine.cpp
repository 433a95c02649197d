// Suite "refine": the Gauss-Newton / PCG solver of the graph-refinement energy (pipeline 1, step 6)
// on the synthetic problems of src/core/slam/synthetic_refine.hpp (0.2 mm noise, 10 % outliers,
// Huber): the 20 x 15 node / 500 match case of PIPELINES.md and larger grids. One record per
// (case, backend): ms per solve (host call to host return, uploads and downloads included), and
// as metrics ms per outer iteration, per PCG iteration, the costs and the iteration counts. The
// "fixed" cases run exactly 6 outer x 20 PCG iterations (no early stop) so that per-iteration
// figures compare across backends; the default cases use GnOptions' defaults (early stops on).
// The "cholesky" cases use the exact linear solver (GnLinearSolver::kCholesky), CPU contexts only.
#include <algorithm>
#include <string>

#include "../src/core/slam/gn_solver.hpp"
#include "../src/core/slam/synthetic_refine.hpp"
#include "bench.hpp"

namespace nrslam::bench {
namespace {

struct RefineCase {
  const char* name;
  int nx, ny, matches;
  bool fixed;
  slam::PoseHandling pose;
  slam::GnLinearSolver linear = slam::GnLinearSolver::kPcg;
};

void RunRefine(const SuiteEnv& env, Reporter& rep) {
  const RefineCase cases[] = {
      {"nodes300_m500", 20, 15, 500, false, slam::PoseHandling::kSchur},
      {"nodes300_m500_fixed6x20", 20, 15, 500, true, slam::PoseHandling::kSchur},
      {"nodes300_m500_fixed6x20_joint", 20, 15, 500, true, slam::PoseHandling::kJoint},
      {"nodes1200_m2000", 40, 30, 2000, false, slam::PoseHandling::kSchur},
      {"nodes4800_m8000", 80, 60, 8000, false, slam::PoseHandling::kSchur},
      {"nodes300_m500_cholesky", 20, 15, 500, false, slam::PoseHandling::kSchur, slam::GnLinearSolver::kCholesky},
      {"nodes1200_m2000_cholesky", 40, 30, 2000, false, slam::PoseHandling::kSchur, slam::GnLinearSolver::kCholesky},
      {"nodes4800_m8000_cholesky", 80, 60, 8000, false, slam::PoseHandling::kSchur, slam::GnLinearSolver::kCholesky},
  };
  const int repeats = env.quick ? 5 : 31;
  for (const RefineCase& c : cases) {
    if (env.quick && c.matches > 2000) continue;
    slam::SyntheticRefineOptions so;
    so.nodes_x = c.nx;
    so.nodes_y = c.ny;
    so.num_matches = c.matches;
    const slam::SyntheticRefine s = slam::MakeSyntheticRefine(so);
    slam::GnOptions o;
    o.pose_handling = c.pose;
    o.linear_solver = c.linear;
    if (c.fixed) {
      o.pcg_tolerance = 1e-30;
      o.function_tolerance = 0;
      o.gradient_tolerance = 0;
    }
    for (const Context& ctx : env.contexts) {
      if (c.linear == slam::GnLinearSolver::kCholesky && ctx.backend() != BackendKind::kCpu) continue;
      slam::SolveSummary last;
      slam::RefineState st;
      auto samples = TimeRepeated(ctx, 2, repeats, [&] {
        st = s.initial;
        last = Check(slam::SolveGaussNewton(ctx, s.problem, o, &st), "refine solve");
      });
      Record r;
      r.suite = "refine";
      r.case_name = c.name;
      r.backend = std::string(ToString(ctx.backend()));
      r.device = ctx.device_name();
      r.items = static_cast<double>(c.matches);
      r.samples_ms = samples;
      const double med = r.median_ms();
      r.Metric("nodes", static_cast<double>(s.problem.num_nodes));
      r.Metric("arap_edges", static_cast<double>(s.problem.arap.size()));
      r.Metric("pose_handling", std::string(slam::ToString(c.pose)));
      r.Metric("linear_solver", std::string(slam::ToString(c.linear)));
      r.Metric("iterations", static_cast<double>(last.iterations));
      r.Metric("accepted_steps", static_cast<double>(last.accepted_steps));
      r.Metric("pcg_iterations_total", static_cast<double>(last.pcg_iterations_total));
      r.Metric("ms_per_iteration", med / std::max(1, last.iterations));
      r.Metric("ms_per_pcg_iteration", med / std::max(1, last.pcg_iterations_total));
      r.Metric("initial_cost", last.initial_cost);
      r.Metric("final_cost", last.final_cost);
      r.Metric("termination", last.termination);
      const slam::RefineErrors e = slam::CompareRefine(st, s.truth);
      r.Metric("gt_rotation_deg", e.rotation_deg);
      r.Metric("gt_centre_mm", e.translation * 1e3);
      r.Metric("gt_displacement_rms_mm", e.displacement_rms * 1e3);
      rep.Add(std::move(r));
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("refine", "Gauss-Newton refinement (PCG; exact Cholesky on the CPU): 500 matches / 300 nodes and larger, per solve and per iteration",
                   RunRefine);

}  // namespace nrslam::bench
