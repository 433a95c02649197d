// Internal: Levenberg-Marquardt / Gauss-Newton with a matrix-free preconditioned conjugate-gradient
// inner solver for the graph-refinement energy of pipeline 1 (refine_problem.hpp). CPU (TBB, the
// oracle) and CUDA (one persistent kernel for the whole solve) backends; docs/refine_solver.md.
//
// One outer iteration:
//   1. linearise at the current state: residuals, IRLS weights W_m = w_m rho'(s_m) of the Huber
//      rule, gradient g = J^T W r, the 6 x 6 pose block and the node diagonals of H = J^T W J;
//   2. solve (H + lambda D) delta = -g by PCG, D = diag(H) clamped to [1e-6, 1e32] (Marquardt),
//      matrix-free (J^T W J v from the edges, the Jacobian is never formed);
//   3. apply the step (pose on the left of camera -> world, see kernels/refine_kernels.hpp) and
//      evaluate the true robust cost; accept only if it decreased (lambda shrinks by the gain ratio
//      rule), else reject, restore and raise lambda (x nu, nu doubles). The cost never increases.
// Pose handling: kSchur eliminates the pose (6 unknowns) exactly each product, PCG runs on the
// node Schur complement S = C - B^T A^{-1} B with its exact 3 x 3 diagonal blocks as preconditioner;
// kJoint keeps the pose in the PCG vector with the 6 x 6 block (inverse) as its preconditioner.
#pragma once

#include <string>
#include <string_view>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "refine_problem.hpp"

namespace nrslam::slam {

enum class PoseHandling { kSchur, kJoint };
NRSLAM_EXPORT std::string_view ToString(PoseHandling p);  // "schur", "joint"

// The linear solver of each outer iteration.
//   kPcg: matrix-free PCG (both backends; the CUDA backend's only solver);
//   kCholesky: exact, CPU backend only. The node block of the damped system is K (x) I_3 with K the
//     N x N scalar matrix of the node graph (backends/cpu/refine_node_cholesky.hpp): one sparse
//     Cholesky factor of K (AMD ordering, analysed once per solve) serves the three axes, and the
//     pose is eliminated by its 6 x 6 Schur complement. Exact steps, as Ceres' sparse normal
//     Cholesky takes, at a 17th of that factor's flops on the tracking bench's problem.
//     pose_handling and the pcg_* options are not used.
enum class GnLinearSolver { kPcg, kCholesky };
NRSLAM_EXPORT std::string_view ToString(GnLinearSolver s);  // "pcg", "cholesky"

struct NRSLAM_EXPORT GnOptions {
  // Outer (LM) iterations, accepted and rejected steps together. >= 1.
  int max_iterations = 6;
  // PCG iterations per outer iteration at most. >= 1.
  int pcg_iterations = 20;
  // PCG stops when sqrt(r^T M^-1 r / r0^T M^-1 r0) <= this (relative preconditioned residual). (0, 1).
  double pcg_tolerance = 1e-3;
  // Initial LM damping lambda: H_ii += lambda * D_ii. >= 0 (0 = pure Gauss-Newton until a rejection).
  double initial_lambda = 1e-4;
  // Damping bounds; a rejection with lambda already at max_lambda stops the solve. 0 < min < max.
  double min_lambda = 1e-12;
  double max_lambda = 1e16;
  // Stop after an accepted step whose relative cost decrease (old - new) / old is below this. >= 0.
  double function_tolerance = 1e-7;
  // Stop when max |g_j| (gradient of the cost) is below this. >= 0.
  double gradient_tolerance = 1e-14;
  // How the pose block enters the linear solve (see the file comment).
  PoseHandling pose_handling = PoseHandling::kSchur;
  // kCholesky on a CUDA context is kUnavailable.
  GnLinearSolver linear_solver = GnLinearSolver::kPcg;
  // Time budget of the solve, ms: on the CPU backend the solve stops after the outer iteration
  // during which the budget ran out ("max_time"; at least one iteration runs, as in Ceres). The CUDA
  // kernel does not apply it. 0 = none. >= 0.
  double max_time_ms = 0;

  Status Validate() const;
};

struct NRSLAM_EXPORT SolveSummary {
  double initial_cost = 0;  // EvaluateCost at the input state
  double final_cost = 0;    // EvaluateCost at the returned state (<= initial_cost)
  int iterations = 0;       // outer iterations run (accepted + rejected)
  int accepted_steps = 0;
  int pcg_iterations_total = 0;
  bool cost_decreased = false;  // final_cost < initial_cost
  double final_lambda = 0;
  double ms = 0;                // wall time of the call, uploads and downloads included
  BackendKind backend = BackendKind::kCpu;
  PoseHandling pose_handling = PoseHandling::kSchur;
  GnLinearSolver linear_solver = GnLinearSolver::kPcg;
  // "max_iterations", "function_tolerance", "gradient_tolerance", "max_lambda" (no decreasing
  // step found with the largest damping), "max_time" (GnOptions::max_time_ms, CPU).
  std::string termination;

  std::string BriefReport() const;
};

// Checks the problem and the state against each other; the message names the bad edge or field, e.g.
// "RefineProblem.matches[17].node[3] = 512: must be -1 or a node index in [0, 300)". Also rejects
// an empty problem (no nodes or no match edges: the pose is then unobservable).
NRSLAM_EXPORT Status ValidateRefine(const RefineProblem& p, const RefineState& s);

// Minimises the refinement energy from *state (its input is the initial guess; on success it holds
// the solution). Runs on ctx's backend; on CUDA all iterations stay on the device and only the
// summary and the final state come back. The state is unchanged when an error is returned.
NRSLAM_EXPORT Expected<SolveSummary> SolveGaussNewton(const Context& ctx, const RefineProblem& p, const GnOptions& o,
                                                      RefineState* state);

}  // namespace nrslam::slam
