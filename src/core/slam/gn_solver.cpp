// Gauss-Newton / PCG solver of the refinement energy: options, input checks, the node-side layout
// and the dispatch to the CPU or CUDA backend (src/backends/cpu/refine_cpu.cpp, cuda/refine_cuda.cu).
#include "slam/gn_solver.hpp"

#include <chrono>
#include <cmath>
#include <sstream>

#include "backends/refine_ops.hpp"
#include "validate.hpp"

namespace nrslam::slam {

std::string_view ToString(PoseHandling p) {
  switch (p) {
    case PoseHandling::kSchur: return "schur";
    case PoseHandling::kJoint: return "joint";
  }
  return "unknown";
}

std::string_view ToString(GnLinearSolver s) {
  switch (s) {
    case GnLinearSolver::kPcg: return "pcg";
    case GnLinearSolver::kCholesky: return "cholesky";
  }
  return "unknown";
}

Status GnOptions::Validate() const {
  constexpr const char* kOwner = "GnOptions";
  NRSLAM_OPTION_GE(kOwner, max_iterations, 1);
  NRSLAM_OPTION_GE(kOwner, pcg_iterations, 1);
  NRSLAM_OPTION_FINITE(kOwner, pcg_tolerance);
  NRSLAM_OPTION_GT(kOwner, pcg_tolerance, 0);
  NRSLAM_OPTION_LT(kOwner, pcg_tolerance, 1);
  NRSLAM_OPTION_FINITE(kOwner, min_lambda);
  NRSLAM_OPTION_GT(kOwner, min_lambda, 0);
  NRSLAM_OPTION_FINITE(kOwner, max_lambda);
  NRSLAM_CHECK_OPTION(kOwner, max_lambda, max_lambda > min_lambda, "> min_lambda");
  NRSLAM_OPTION_FINITE(kOwner, initial_lambda);
  NRSLAM_CHECK_OPTION(kOwner, initial_lambda, initial_lambda >= min_lambda && initial_lambda <= max_lambda,
                      "in [min_lambda, max_lambda]");
  NRSLAM_OPTION_FINITE(kOwner, function_tolerance);
  NRSLAM_OPTION_GE(kOwner, function_tolerance, 0);
  NRSLAM_OPTION_FINITE(kOwner, gradient_tolerance);
  NRSLAM_OPTION_GE(kOwner, gradient_tolerance, 0);
  NRSLAM_OPTION_FINITE(kOwner, max_time_ms);
  NRSLAM_OPTION_GE(kOwner, max_time_ms, 0);
  if (pose_handling != PoseHandling::kSchur && pose_handling != PoseHandling::kJoint)
    return InvalidArgument("GnOptions.pose_handling: unknown value");
  if (linear_solver != GnLinearSolver::kPcg && linear_solver != GnLinearSolver::kCholesky)
    return InvalidArgument("GnOptions.linear_solver: unknown value");
  return Status::Ok();
}

std::string SolveSummary::BriefReport() const {
  std::ostringstream os;
  if (linear_solver == GnLinearSolver::kCholesky)
    os << "GN/Cholesky (" << ToString(backend) << "): cost " << initial_cost << " -> " << final_cost << ", "
       << iterations << " iterations (" << accepted_steps << " accepted), " << ms << " ms, " << termination;
  else
    os << "GN/PCG (" << ToString(backend) << ", " << ToString(pose_handling) << "): cost " << initial_cost << " -> "
       << final_cost << ", " << iterations << " iterations (" << accepted_steps << " accepted), "
       << pcg_iterations_total << " PCG iterations, " << ms << " ms, " << termination;
  return os.str();
}

namespace {
bool Finite(float v) { return std::isfinite(v); }
bool Finite3(const float* v) { return Finite(v[0]) && Finite(v[1]) && Finite(v[2]); }
bool Finite3(const Float3& v) { return Finite(v.x) && Finite(v.y) && Finite(v.z); }
std::string Edge(const char* what, std::size_t i) { return std::string("RefineProblem.") + what + "[" + std::to_string(i) + "]"; }
}  // namespace

Status ValidateRefine(const RefineProblem& p, const RefineState& s) {
  if (p.num_nodes <= 0)
    return InvalidArgument("RefineProblem.num_nodes = " + std::to_string(p.num_nodes) +
                           ": empty problem, must be > 0");
  if (p.matches.empty())
    return InvalidArgument("RefineProblem.matches is empty: the camera pose is unobservable without match edges");
  if (!std::isfinite(p.lambda) || p.lambda < 0)
    return InvalidArgument("RefineProblem.lambda = " + std::to_string(p.lambda) + ": must be finite and >= 0");
  if (!std::isfinite(p.prior) || p.prior < 0)
    return InvalidArgument("RefineProblem.prior = " + std::to_string(p.prior) + ": must be finite and >= 0");
  if (!std::isfinite(p.huber_delta))
    return InvalidArgument("RefineProblem.huber_delta: must be finite (<= 0 disables the robust loss)");
  const auto n = static_cast<std::size_t>(p.num_nodes);
  if (p.displacement_init.size() != n)
    return InvalidArgument("RefineProblem.displacement_init has " + std::to_string(p.displacement_init.size()) +
                           " entries: must have num_nodes = " + std::to_string(n));
  for (std::size_t i = 0; i < n; ++i)
    if (!Finite3(p.displacement_init[i]))
      return InvalidArgument(Edge("displacement_init", i) + " is not finite");
  for (std::size_t i = 0; i < p.matches.size(); ++i) {
    const MatchEdge& m = p.matches[i];
    if (!Finite3(m.p)) return InvalidArgument(Edge("matches", i) + ".p (observation) is not finite");
    if (!Finite3(m.c)) return InvalidArgument(Edge("matches", i) + ".c (canonical position) is not finite");
    if (!Finite(m.weight) || !(m.weight > 0))
      return InvalidArgument(Edge("matches", i) + ".weight = " + std::to_string(m.weight) + ": must be finite and > 0");
    for (int k = 0; k < kMaxEdgeNodes; ++k) {
      if (m.node[k] == -1) continue;
      if (m.node[k] < 0 || m.node[k] >= p.num_nodes)
        return OutOfRange(Edge("matches", i) + ".node[" + std::to_string(k) + "] = " + std::to_string(m.node[k]) +
                          ": must be -1 or a node index in [0, " + std::to_string(p.num_nodes) + ")");
      if (!Finite(m.w[k]) || m.w[k] < 0)
        return InvalidArgument(Edge("matches", i) + ".w[" + std::to_string(k) + "] = " + std::to_string(m.w[k]) +
                               ": must be finite and >= 0");
    }
  }
  for (std::size_t i = 0; i < p.arap.size(); ++i) {
    const ArapEdge& e = p.arap[i];
    if (e.a < 0 || e.a >= p.num_nodes || e.b < 0 || e.b >= p.num_nodes)
      return OutOfRange(Edge("arap", i) + " = (" + std::to_string(e.a) + ", " + std::to_string(e.b) +
                        "): node indices must be in [0, " + std::to_string(p.num_nodes) + ")");
    if (!Finite(e.weight) || e.weight < 0)
      return InvalidArgument(Edge("arap", i) + ".weight = " + std::to_string(e.weight) + ": must be finite and >= 0");
  }
  if (s.d.size() != n)
    return InvalidArgument("RefineState.d has " + std::to_string(s.d.size()) + " entries: must have num_nodes = " +
                           std::to_string(n));
  for (std::size_t i = 0; i < n; ++i)
    if (!Finite3(s.d[i])) return InvalidArgument("RefineState.d[" + std::to_string(i) + "] is not finite");
  for (int i = 0; i < 9; ++i)
    if (!std::isfinite(s.R[i])) return InvalidArgument("RefineState.R is not finite");
  for (int i = 0; i < 3; ++i)
    if (!std::isfinite(s.t[i])) return InvalidArgument("RefineState.t is not finite");
  // R must be a rotation (the pose update keeps it one).
  double err = 0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double v = 0;
      for (int k = 0; k < 3; ++k) v += s.R[k * 3 + i] * s.R[k * 3 + j];
      err = std::max(err, std::abs(v - (i == j ? 1.0 : 0.0)));
    }
  const double det = s.R[0] * (s.R[4] * s.R[8] - s.R[5] * s.R[7]) - s.R[1] * (s.R[3] * s.R[8] - s.R[5] * s.R[6]) +
                     s.R[2] * (s.R[3] * s.R[7] - s.R[4] * s.R[6]);
  if (err > 1e-6 || det < 0)
    return InvalidArgument("RefineState.R is not a rotation (|R^T R - I| = " + std::to_string(err) +
                           ", det = " + std::to_string(det) + ")");
  return Status::Ok();
}

}  // namespace nrslam::slam


namespace nrslam::slam {

Expected<SolveSummary> SolveGaussNewton(const Context& ctx, const RefineProblem& p, const GnOptions& o,
                                        RefineState* state) {
  const auto t0 = std::chrono::steady_clock::now();
  if (!ctx.valid()) return InvalidArgument("SolveGaussNewton: empty Context");
  if (state == nullptr) return InvalidArgument("SolveGaussNewton: state is null");
  NRSLAM_RETURN_IF_ERROR(o.Validate());
  NRSLAM_RETURN_IF_ERROR(ValidateRefine(p, *state));
  const backends::RefineLayout layout = backends::BuildRefineLayout(p);
  SolveSummary summary;
  summary.backend = ctx.backend();
  summary.pose_handling = o.pose_handling;
  summary.linear_solver = o.linear_solver;
  Status s;
  if (ctx.backend() == BackendKind::kCuda && o.linear_solver == GnLinearSolver::kCholesky) {
    s = Unavailable("linear_solver cholesky runs on the CPU backend only (use pcg on a CUDA context)");
  } else if (ctx.backend() == BackendKind::kCuda) {
#if NRSLAM_WITH_CUDA
    s = backends::cuda::SolveRefine(ctx, p, layout, o, state, &summary);
#else
    s = Unavailable("SolveGaussNewton: CUDA context in a build without CUDA");
#endif
  } else {
    s = backends::cpu::SolveRefine(ctx, p, layout, o, state, &summary);
  }
  if (!s.ok()) return s.Prepend("SolveGaussNewton");
  summary.cost_decreased = summary.final_cost < summary.initial_cost;
  summary.ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return summary;
}

}  // namespace nrslam::slam
