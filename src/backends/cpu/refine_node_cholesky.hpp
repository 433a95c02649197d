// Internal: the exact linear solver of the CPU Gauss-Newton refinement (GnLinearSolver::kCholesky).
//
// The node-node block of the damped normal equations is a Kronecker product C = K (x) I_3: every
// node Jacobian of a match edge is a multiple of I_3 (kernels/refine_kernels.hpp), ARAP and the prior
// are isotropic, and so is the Marquardt diagonal (the node diagonal c_i is the same on its three
// axes). K is the N x N scalar matrix
//   K_ij = sum_m W_m w_mi w_mj - lambda sum_{e = (i, j)} w_e          (i != j)
//   K_ii = c_i + lambda_LM clamp(c_i)                                  (given by the caller)
// so one sparse Cholesky factor of K serves all three axes: 17 times fewer flops than a factor of
// the 3N x 3N block matrix (what Ceres' sparse normal Cholesky factors) on the tracking bench's
// problem, 0.12 against 2.0 Mflop. The pose is eliminated on top of it (6 x 6 Schur complement,
// refine_cpu_solver.hpp). Plain declarations only: the Eigen implementation is in
// refine_node_cholesky.cpp (this header is also included by CUDA code).
#pragma once

#include <memory>

#include "slam/refine_problem.hpp"

namespace nrslam::backends::cpu {

class NodeCholesky {
 public:
  virtual ~NodeCholesky() = default;
  // Pattern of K for this problem and its fill-reducing (AMD) symbolic analysis; once per solve.
  virtual bool Analyze(const slam::RefineProblem& p) = 0;
  // Assembles K from the IRLS weights W (one per match edge) and the diagonal kdiag (one per node)
  // and factors it; false when K is not positive definite.
  virtual bool Factor(const double* W, const double* kdiag) = 0;
  // Solves K X = B in place, B column-major num_nodes x ncols.
  virtual void Solve(double* B, int ncols) = 0;
};

// Eigen's simplicial LLT with AMD ordering.
std::unique_ptr<NodeCholesky> MakeNodeCholesky();

}  // namespace nrslam::backends::cpu
