#include "slam/ceres_refine.hpp"

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <Eigen/Geometry>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <memory>

#include "env_flag.hpp"

namespace nrslam::slam {
namespace {

Eigen::Matrix3d Hat(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}

Eigen::Matrix3d ExpSO3(const Eigen::Vector3d& w) {
  const double th = w.norm();
  if (th < 1e-12) return Eigen::Matrix3d::Identity() + Hat(w);
  return Eigen::AngleAxisd(th, w / th).toRotationMatrix();
}

// Right Jacobian of SO(3): d Exp(w + dw) = Exp(w) Exp(J_r(w) dw).
Eigen::Matrix3d RightJacobian(const Eigen::Vector3d& w) {
  const double th2 = w.squaredNorm();
  const Eigen::Matrix3d W = Hat(w);
  if (th2 < 1e-10) return Eigen::Matrix3d::Identity() - 0.5 * W + W * W / 6.0;
  const double th = std::sqrt(th2);
  return Eigen::Matrix3d::Identity() - (1 - std::cos(th)) / th2 * W + (th - std::sin(th)) / (th2 * th) * W * W;
}

// Match edge in the camera-to-world parametrisation: R_wc = R0 Exp(omega), t_wc; residual
// sqrt(w_m) (R_wc p + t_wc - sum_k w_k d_k - c). Blocks: omega(3), t_wc(3), d_k(3) for each used slot.
class MatchCost final : public ceres::CostFunction {
 public:
  MatchCost(const MatchEdge& m, const Eigen::Matrix3d& R0, int used) : m_(m), R0_(R0), used_(used) {
    set_num_residuals(3);
    mutable_parameter_block_sizes()->push_back(3);
    mutable_parameter_block_sizes()->push_back(3);
    for (int k = 0; k < used; ++k) mutable_parameter_block_sizes()->push_back(3);
    sw_ = std::sqrt(static_cast<double>(m.weight));
  }
  bool Evaluate(double const* const* x, double* r, double** J) const override {
    const Eigen::Map<const Eigen::Vector3d> omega(x[0]), t(x[1]);
    const Eigen::Matrix3d E = ExpSO3(omega);
    const Eigen::Matrix3d R = R0_ * E;
    const Eigen::Vector3d p(m_.p[0], m_.p[1], m_.p[2]);
    Eigen::Vector3d res = R * p + t - Eigen::Vector3d(m_.c[0], m_.c[1], m_.c[2]);
    for (int k = 0; k < used_; ++k) res -= static_cast<double>(m_.w[slot(k)]) * Eigen::Map<const Eigen::Vector3d>(x[2 + k]);
    Eigen::Map<Eigen::Vector3d> rmap(r);
    rmap = sw_ * res;
    if (J) {
      if (J[0]) {
        Eigen::Map<Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> j(J[0]);
        j = -sw_ * R * Hat(p) * RightJacobian(omega);
      }
      if (J[1]) {
        Eigen::Map<Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> j(J[1]);
        j = sw_ * Eigen::Matrix3d::Identity();
      }
      for (int k = 0; k < used_; ++k)
        if (J[2 + k]) {
          Eigen::Map<Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> j(J[2 + k]);
          j = -sw_ * static_cast<double>(m_.w[slot(k)]) * Eigen::Matrix3d::Identity();
        }
    }
    return true;
  }

 private:
  // The k-th used slot (slots with node < 0 are skipped).
  int slot(int k) const {
    int seen = 0;
    for (int s = 0; s < kMaxEdgeNodes; ++s)
      if (m_.node[s] >= 0 && seen++ == k) return s;
    return 0;
  }
  MatchEdge m_;
  Eigen::Matrix3d R0_;
  int used_;
  double sw_ = 1;
};

// s (d_a - d_b), or s (d - d0) for the prior (one block).
class DifferenceCost final : public ceres::SizedCostFunction<3, 3, 3> {
 public:
  explicit DifferenceCost(double s) : s_(s) {}
  bool Evaluate(double const* const* x, double* r, double** J) const override {
    for (int i = 0; i < 3; ++i) r[i] = s_ * (x[0][i] - x[1][i]);
    if (J) {
      for (int b = 0; b < 2; ++b)
        if (J[b]) {
          std::fill(J[b], J[b] + 9, 0.0);
          for (int i = 0; i < 3; ++i) J[b][i * 3 + i] = b == 0 ? s_ : -s_;
        }
    }
    return true;
  }

 private:
  double s_;
};

class PriorCost final : public ceres::SizedCostFunction<3, 3> {
 public:
  PriorCost(double s, const Float3& d0) : s_(s), d0_{d0.x, d0.y, d0.z} {}
  bool Evaluate(double const* const* x, double* r, double** J) const override {
    for (int i = 0; i < 3; ++i) r[i] = s_ * (x[0][i] - d0_[i]);
    if (J && J[0]) {
      std::fill(J[0], J[0] + 9, 0.0);
      for (int i = 0; i < 3; ++i) J[0][i * 3 + i] = s_;
    }
    return true;
  }

 private:
  double s_;
  double d0_[3];
};

bool Finite3(const float* v) { return std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2]); }

}  // namespace

Status ValidateRefineProblem(const RefineProblem& p, const RefineState& s) {
  if (p.num_nodes < 0) return InvalidArgument("RefineProblem: num_nodes < 0");
  if (static_cast<int>(s.d.size()) != p.num_nodes)
    return InvalidArgument("RefineProblem: state has " + std::to_string(s.d.size()) + " displacements for " +
                           std::to_string(p.num_nodes) + " nodes");
  if (!p.displacement_init.empty() && static_cast<int>(p.displacement_init.size()) != p.num_nodes)
    return InvalidArgument("RefineProblem: displacement_init has " + std::to_string(p.displacement_init.size()) +
                           " entries for " + std::to_string(p.num_nodes) + " nodes");
  if (!(p.lambda >= 0) || !(p.prior >= 0) || !std::isfinite(p.lambda) || !std::isfinite(p.prior) ||
      !std::isfinite(p.huber_delta))
    return InvalidArgument("RefineProblem: lambda, prior and huber_delta must be finite, lambda and prior >= 0");
  for (std::size_t i = 0; i < p.matches.size(); ++i) {
    const MatchEdge& m = p.matches[i];
    const std::string where = "RefineProblem: match edge " + std::to_string(i);
    if (!Finite3(m.p) || !Finite3(m.c)) return InvalidArgument(where + " has a non-finite position");
    if (!(m.weight > 0) || !std::isfinite(m.weight)) return InvalidArgument(where + " has weight <= 0 or non-finite");
    for (int k = 0; k < kMaxEdgeNodes; ++k) {
      if (m.node[k] >= p.num_nodes) return OutOfRange(where + " names node " + std::to_string(m.node[k]) +
                                                      " of " + std::to_string(p.num_nodes));
      if (m.node[k] >= 0 && !std::isfinite(m.w[k])) return InvalidArgument(where + " has a non-finite skinning weight");
      for (int j = 0; j < k; ++j)
        if (m.node[k] >= 0 && m.node[j] == m.node[k])
          return InvalidArgument(where + " names node " + std::to_string(m.node[k]) + " twice");
    }
  }
  for (std::size_t i = 0; i < p.arap.size(); ++i) {
    const ArapEdge& a = p.arap[i];
    if (a.a < 0 || a.b < 0 || a.a >= p.num_nodes || a.b >= p.num_nodes || a.a == a.b)
      return OutOfRange("RefineProblem: ARAP edge " + std::to_string(i) + " (" + std::to_string(a.a) + ", " +
                        std::to_string(a.b) + ") is not a pair of distinct nodes of " + std::to_string(p.num_nodes));
    if (!(a.weight >= 0) || !std::isfinite(a.weight))
      return InvalidArgument("RefineProblem: ARAP edge " + std::to_string(i) + " has a negative or non-finite weight");
  }
  for (int i = 0; i < 9; ++i)
    if (!std::isfinite(s.R[i])) return InvalidArgument("RefineState: non-finite rotation");
  for (int i = 0; i < 3; ++i)
    if (!std::isfinite(s.t[i])) return InvalidArgument("RefineState: non-finite translation");
  return Status::Ok();
}

Expected<CeresRefineSummary> SolveCeres(const RefineProblem& p, const CeresRefineOptions& o, RefineState* state) {
  if (state == nullptr) return InvalidArgument("SolveCeres: state is null");
  NRSLAM_RETURN_IF_ERROR(ValidateRefineProblem(p, *state));
  if (p.matches.empty()) return InvalidArgument("SolveCeres: the problem has no match edges");
  const auto t0 = std::chrono::steady_clock::now();
  CeresRefineSummary out;
  out.initial_cost = EvaluateCost(p, *state);

  // Camera-to-world parametrisation around the initial pose.
  const Eigen::Matrix3d R_cw = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(state->R);
  const Eigen::Vector3d t_cw(state->t[0], state->t[1], state->t[2]);
  const Eigen::Matrix3d R0 = R_cw.transpose();
  double omega[3] = {0, 0, 0};
  Eigen::Vector3d t_wc = -R0 * t_cw;
  std::vector<double> d(3 * static_cast<std::size_t>(p.num_nodes));
  for (int i = 0; i < p.num_nodes; ++i) {
    d[3 * i] = state->d[i].x;
    d[3 * i + 1] = state->d[i].y;
    d[3 * i + 2] = state->d[i].z;
  }
  std::vector<char> used_node(p.num_nodes, 0);

  ceres::Problem::Options po;
  po.cost_function_ownership = ceres::TAKE_OWNERSHIP;
  po.loss_function_ownership = ceres::TAKE_OWNERSHIP;
  ceres::Problem problem(po);
  problem.AddParameterBlock(omega, 3);
  problem.AddParameterBlock(t_wc.data(), 3);
  for (int i = 0; i < p.num_nodes; ++i) problem.AddParameterBlock(&d[3 * i], 3);
  std::vector<double*> blocks;
  for (const MatchEdge& m : p.matches) {
    blocks.assign({omega, t_wc.data()});
    for (int k = 0; k < kMaxEdgeNodes; ++k)
      if (m.node[k] >= 0) {
        blocks.push_back(&d[3 * m.node[k]]);
        used_node[m.node[k]] = 1;
      }
    const int used = static_cast<int>(blocks.size()) - 2;
    ceres::LossFunction* loss = p.huber_delta > 0 ? new ceres::HuberLoss(p.huber_delta) : nullptr;
    problem.AddResidualBlock(new MatchCost(m, R0, used), loss, blocks);
  }
  for (const ArapEdge& a : p.arap) {
    const double s = std::sqrt(p.lambda * a.weight);
    if (s <= 0) continue;
    problem.AddResidualBlock(new DifferenceCost(s), nullptr, &d[3 * a.a], &d[3 * a.b]);
    used_node[a.a] = used_node[a.b] = 1;
  }
  const bool prior = p.prior > 0 && !p.displacement_init.empty();
  for (int i = 0; i < p.num_nodes; ++i) {
    if (prior) {
      problem.AddResidualBlock(new PriorCost(std::sqrt(p.prior), p.displacement_init[i]), nullptr, &d[3 * i]);
    } else if (!used_node[i]) {
      problem.SetParameterBlockConstant(&d[3 * i]);
    }
  }

  ceres::Solver::Options so;
  so.minimizer_type = ceres::TRUST_REGION;
  so.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  so.max_num_iterations = o.max_iterations;
  if (o.max_time_s > 0) so.max_solver_time_in_seconds = o.max_time_s;
  so.num_threads = std::max(1, o.threads);
  so.logging_type = ceres::SILENT;
  so.minimizer_progress_to_stdout = false;
  switch (o.linear_solver) {
    case CeresLinearSolver::kCgnr:
      so.linear_solver_type = ceres::CGNR;
      so.preconditioner_type = ceres::JACOBI;
      break;
    case CeresLinearSolver::kEigenSparse:
      so.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
      so.sparse_linear_algebra_library_type = ceres::EIGEN_SPARSE;
      break;
    case CeresLinearSolver::kSuiteSparse:
      so.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
      so.sparse_linear_algebra_library_type = ceres::SUITE_SPARSE;
      break;
  }
  std::string why;
  if (!so.IsValid(&why)) return Unavailable("SolveCeres: Ceres rejects the solver options: " + why);
  ceres::Solver::Summary summary;
  const auto t_solve = std::chrono::steady_clock::now();
  ceres::Solve(so, &problem, &summary);
  // NRSLAM_CERES_PROFILE=1: where Ceres spends the call (its own timing breakdown), to stderr.
  static const bool profile = detail::EnvFlag("NRSLAM_CERES_PROFILE");
  if (profile) {
    const double setup_ms = std::chrono::duration<double, std::milli>(t_solve - t0).count();
    std::fprintf(stderr,
                 "ceres profile (%zu matches, %zu arap, %d nodes, %d threads): problem set-up %.3f ms; solve %.3f ms = "
                 "preprocessor %.3f + minimizer %.3f (residual evals %.3f, jacobian evals %.3f, linear solver %.3f) + "
                 "postprocessor %.3f; %d iterations\n",
                 p.matches.size(), p.arap.size(), p.num_nodes, so.num_threads, setup_ms, summary.total_time_in_seconds * 1e3,
                 summary.preprocessor_time_in_seconds * 1e3, summary.minimizer_time_in_seconds * 1e3,
                 summary.residual_evaluation_time_in_seconds * 1e3, summary.jacobian_evaluation_time_in_seconds * 1e3,
                 summary.linear_solver_time_in_seconds * 1e3, summary.postprocessor_time_in_seconds * 1e3,
                 static_cast<int>(summary.iterations.size()) - 1);
  }
  out.iterations = static_cast<int>(summary.iterations.size()) - 1;
  out.usable = summary.IsSolutionUsable();
  out.report = summary.BriefReport();
  if (out.usable) {
    const Eigen::Matrix3d R_wc = R0 * Eigen::AngleAxisd(Eigen::Vector3d(omega[0], omega[1], omega[2]).norm(),
                                                        Eigen::Vector3d(omega[0], omega[1], omega[2]).norm() > 0
                                                            ? Eigen::Vector3d(omega[0], omega[1], omega[2]).normalized()
                                                            : Eigen::Vector3d::UnitX())
                                          .toRotationMatrix();
    const Eigen::Matrix3d Rn = R_wc.transpose();
    const Eigen::Vector3d tn = -Rn * t_wc;
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) state->R[r * 3 + c] = Rn(r, c);
    for (int i = 0; i < 3; ++i) state->t[i] = tn(i);
    for (int i = 0; i < p.num_nodes; ++i)
      state->d[i] = {static_cast<float>(d[3 * i]), static_cast<float>(d[3 * i + 1]), static_cast<float>(d[3 * i + 2])};
  }
  out.final_cost = EvaluateCost(p, *state);
  out.ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return out;
}

}  // namespace nrslam::slam
