// nrslam: the non-rigid optimisation of pipeline 2 (seed 001 eq. 6) over a GridDeformationField:
//
//   E = w_r E_reg + w_s E_sparse + w_d E_dense + w_co E_con
//
// with the global motion (R, t) held fixed (it comes from ProjectiveIcp first) and unknowns the
// positions t_i and rotations R_i of the active nodes. Every term is a sum of squares, metres^2:
//   E_reg    = sum over directed lattice edges i->j (6-neighbours, both active)
//                  |(t_i - t_j) - R_i (g_i - g_j)|^2                       (ARAP, local rigidity)
//   E_dense  = sum_k c_k [ (m_k . (S(x_k) - q_k))^2 + w_pp |S(x_k) - q_k|^2 ]  (point-to-plane plus
//              a small point-to-point share w_pp; x_k canonical sample, q_k/m_k the depth map's
//              point/normal from DenseAssociation, c_k its weight)
//   E_sparse = sum_a |S(x_a) - q_a|^2                                      (feature anchors)
//   E_con    = sum_i |t_i - t_i^0|^2                                       (temporal consistency:
//              the seed's garbled E_con is replaced by a pull towards the field at the start of
//              the solve; it fixes nodes no data reaches and the tangential gauge of point-to-plane)
// Samples whose cell is not complete (an inactive corner) are skipped (counted).
//
// Methods:
//   kGaussNewtonPcg: Levenberg-damped Gauss-Newton, each step by PCG with a Jacobi preconditioner,
//     matrix-free (J^T J p from per-residual gathers/scatters); a step that raises the cost is
//     rejected and the damping raised, so the cost never rises. Three-level hierarchy: level l
//     solves for increments on a lattice of spacing s * 2^l that reach the fine nodes by trilinear
//     prolongation (coarse to fine, gn_iterations per level). Runs on the field's backend (CUDA
//     kernels or the CPU oracle: same algorithm, TBB loops).
//   kCeres: Ceres Levenberg-Marquardt on the fine level only (CGNR + Jacobi by default, or sparse
//     normal Cholesky with SuiteSparse, which needs no hierarchy); CPU backend only.
//   kAuto: kCeres on the CPU backend, kGaussNewtonPcg on CUDA.
#pragma once

#include <span>
#include <string>
#include <vector>

#include "nrslam/core/buffer.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/volumetric/grid_deformation_field.hpp"
#include "nrslam/volumetric/keyframe_anchors.hpp"
#include "nrslam/volumetric/nonrigid_types.hpp"

namespace nrslam {

enum class NonRigidMethod { kAuto, kGaussNewtonPcg, kCeres };
NRSLAM_EXPORT std::string_view ToString(NonRigidMethod m);

struct NRSLAM_EXPORT NonRigidSolverOptions {
  NonRigidMethod method = NonRigidMethod::kAuto;
  double w_reg = 20;            // w_r (seed)
  double w_dense = 1;           // w_d
  double w_con = 1;             // w_co of E_con as defined above; 0 drops the term
  double point_to_point = 0.1;  // w_pp inside E_dense, >= 0
  // w_s ramps linearly from sparse_weight_start to sparse_weight_end over sparse_ramp_frames
  // frames (seed: 10 -> 100); SparseWeight(frame) gives it. NonRigidProblem::sparse_weight < 0
  // means "use SparseWeight(frame)".
  double sparse_weight_start = 10, sparse_weight_end = 100;
  int sparse_ramp_frames = 100;
  // Hierarchy levels (1..4), the coarsest first; Gauss-Newton iterations per level (each >= 1);
  // empty = 3 per level (the seed: 3 levels, up to 9 outer iterations, 10 PCG iterations).
  int levels = 3;
  std::vector<int> gn_iterations;
  int pcg_iterations = 10;      // >= 1
  double initial_damping = 1e-3;  // lambda, relative to the diagonal of J^T J; > 0
  int ceres_threads = 0;        // 0 = the context's thread count
  // Ceres' linear solver: false = CGNR with a Jacobi preconditioner, at most ceres_cg_iterations per
  // step (default: at 640x480 scale the direct solver is ~30x slower); true = SPARSE_NORMAL_CHOLESKY
  // (SuiteSparse).
  bool ceres_sparse_cholesky = false;
  int ceres_cg_iterations = 10;  // >= 1 (the seed: 10 PCG iterations)
  Status Validate() const;
  double SparseWeight(int frame) const;
  std::vector<int> iterations_per_level() const;
};

struct NonRigidProblem {
  // Canonical samples and their dense matches (one per sample), on the field's backend; both
  // null = no dense term.
  const Buffer<Float3>* canonical_points = nullptr;
  const Buffer<DenseMatch>* dense = nullptr;
  std::span<const SparseAnchor> anchors;  // host; targets in the frame S maps to
  double sparse_weight = -1;              // < 0: options.SparseWeight(frame)
  int frame = 0;
};

struct NonRigidReport {
  double initial_cost = 0, final_cost = 0;  // E (not halved)
  double final_reg = 0, final_dense = 0, final_sparse = 0, final_con = 0;  // weighted terms
  int iterations = 0;           // Gauss-Newton / LM iterations over all levels
  int accepted = 0;             // steps that lowered the cost
  int pcg_iterations = 0;       // total
  std::size_t dense_terms = 0, sparse_terms = 0, skipped = 0, arap_edges = 0;
  std::vector<int> nodes_per_level;  // coarsest first (GN/PCG); {num_nodes} for Ceres
  std::string method;           // "gauss_newton_pcg" or "ceres"
  BackendKind backend = BackendKind::kCpu;
  // Ceres only: its time split, seconds (preprocessing, residual + Jacobian evaluation, linear solves).
  double ceres_preprocess_s = 0, ceres_evaluate_s = 0, ceres_linear_s = 0;
};

class NRSLAM_EXPORT NonRigidSolver {
 public:
  static Expected<NonRigidSolver> Create(const NonRigidSolverOptions& options = {});

  // Minimises E over the field's nodes, in place. Errors: invalid problem (sizes, buffers on
  // another backend, non-finite anchors), no active node, kCeres asked on the CUDA backend.
  Expected<NonRigidReport> Solve(GridDeformationField& field, const NonRigidProblem& problem) const;

  // E of the field's current state for a problem (the cost the solver reports).
  Expected<NonRigidReport> Evaluate(const GridDeformationField& field, const NonRigidProblem& problem) const;

  const NonRigidSolverOptions& options() const { return options_; }

 private:
  NonRigidSolverOptions options_;
};

}  // namespace nrslam
