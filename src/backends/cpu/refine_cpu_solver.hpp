// Internal: the CPU Levenberg-Marquardt / PCG solver of the refinement energy (the oracle of the
// CUDA backend), templated on how a pass's chunks are run: refine_cpu.cpp runs them with TBB in
// the context's arena; a serial runner gives the same numbers (chunk partial sums are added in
// chunk order, so results do not depend on the scheduling). Double precision throughout; node
// displacements are rounded to float (RefineState's type) before every cost evaluation, so the
// accepted costs are those of the returned state. No TBB or CUDA in this header.
#pragma once

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "backends/cpu/refine_node_cholesky.hpp"
#include "backends/refine_layout.hpp"
#include "kernels/refine_kernels.hpp"
#include "slam/gn_solver.hpp"

namespace nrslam::backends::cpu {
namespace refine_detail {

namespace kr = kernels::refine;
using slam::MatchEdge;

constexpr double kMinDiag = 1e-6, kMaxDiag = 1e32;  // Ceres' LM diagonal clamp
double ClampDiag(double v) { return std::min(std::max(v, kMinDiag), kMaxDiag); }

// Per-chunk partial sums of the match passes: pose gradient (6), H_pp (21), cost (1).
struct Partial {
  double v[28];
};

template <typename Runner>
class Solver {
 public:
  Solver(const Runner& run, int threads, const slam::RefineProblem& p, const RefineLayout& l, const slam::GnOptions& o,
         NodeCholesky* chol)
      : run_(run), p_(p), l_(l), o_(o), chol_(chol), M_(static_cast<int>(p.matches.size())), N_(p.num_nodes) {
    threads = std::max(1, threads);
    // Small passes run inline: a TBB dispatch costs more than a few hundred edges of work.
    match_chunks_ = M_ >= 256 ? std::min(4 * threads, (M_ + 127) / 128) : 1;
    node_chunks_ = N_ >= 256 ? std::min(4 * threads, (N_ + 127) / 128) : 1;
    x_.resize(3 * M_);
    wr_.resize(3 * M_);
    W_.resize(M_);
    u_.resize(3 * M_);
    const std::size_t n3 = 3 * static_cast<std::size_t>(N_);
    g_.resize(n3);
    c_.resize(N_);
    s_.resize(n3);
    q_.resize(N_);
    minv_.resize(6 * static_cast<std::size_t>(N_));
    const std::size_t v = n3 + 6;  // PCG vectors: node part [0, 3N), pose part [3N, 3N + 6) (joint)
    px_.resize(v);
    pr_.resize(v);
    pz_.resize(v);
    pp_.resize(v);
    pq_.resize(v);
    b_.resize(v);
    mpart_.resize(match_chunks_);
    npart_.resize(node_chunks_);
    if (chol_ != nullptr) {
      kdiag_.resize(N_);
      rhs_.resize(static_cast<std::size_t>(N_) * 11);
    }
  }

  Status Run(slam::RefineState* state, slam::SolveSummary* sum) {
    const auto t_start = std::chrono::steady_clock::now();
    if (chol_ != nullptr && !chol_->Analyze(p_))
      return InternalError("the symbolic analysis of the node matrix failed");
    std::memcpy(R_, state->R, sizeof(R_));
    std::memcpy(t_, state->t, sizeof(t_));
    d_ = state->d;
    dtry_ = d_;
    double cost = Cost(R_, t_, d_);
    sum->initial_cost = cost;
    double lambda = o_.initial_lambda, nu = 2;
    bool linearised = false;
    std::string termination = "max_iterations";
    int it = 0;
    for (; it < o_.max_iterations; ++it) {
      if (!linearised) {
        Linearise();
        linearised = true;
        double gmax = 0;
        for (double v : g_) gmax = std::max(gmax, std::abs(v));
        for (double v : gp_) gmax = std::max(gmax, std::abs(v));
        if (gmax <= o_.gradient_tolerance) {
          termination = "gradient_tolerance";
          break;
        }
      }
      double step_pose[6];
      double pred = 0;
      const bool solved = SolveStep(lambda, step_pose, &pred, sum);
      bool accepted = false;
      double new_cost = cost;
      if (solved) {
        double Rn[9], tn[3];
        kr::ApplyPoseStep(R_, t_, step_pose, Rn, tn);
        for (int i = 0; i < N_; ++i) {
          dtry_[i].x = static_cast<float>(d_[i].x + px_[3 * i + 0]);
          dtry_[i].y = static_cast<float>(d_[i].y + px_[3 * i + 1]);
          dtry_[i].z = static_cast<float>(d_[i].z + px_[3 * i + 2]);
        }
        new_cost = Cost(Rn, tn, dtry_);
        if (std::isfinite(new_cost) && new_cost < cost) {
          accepted = true;
          std::memcpy(R_, Rn, sizeof(R_));
          std::memcpy(t_, tn, sizeof(t_));
          std::swap(d_, dtry_);
        }
      }
      if (accepted) {
        ++sum->accepted_steps;
        const double rho = pred > 0 ? (cost - new_cost) / pred : 0.0;
        const double f = std::max(1.0 / 3.0, 1.0 - std::pow(2.0 * rho - 1.0, 3));
        lambda = std::max(o_.min_lambda, lambda * f);
        nu = 2;
        const double rel = (cost - new_cost) / std::max(cost, 1e-300);
        cost = new_cost;
        linearised = false;
        if (rel <= o_.function_tolerance) {
          ++it;
          termination = "function_tolerance";
          break;
        }
      } else {
        if (lambda >= o_.max_lambda) {
          ++it;
          termination = "max_lambda";
          break;
        }
        lambda = std::min(o_.max_lambda, lambda * nu);
        nu *= 2;
      }
      if (o_.max_time_ms > 0 && it + 1 < o_.max_iterations &&
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t_start).count() >=
              o_.max_time_ms) {
        ++it;
        termination = "max_time";
        break;
      }
    }
    sum->iterations = it;
    sum->final_cost = cost;
    sum->final_lambda = lambda;
    sum->termination = termination;
    std::memcpy(state->R, R_, sizeof(R_));
    std::memcpy(state->t, t_, sizeof(t_));
    state->d = d_;
    return Status::Ok();
  }

 private:
  template <typename F>
  void Chunks(int n, int chunks, F&& f) const {
    if (chunks <= 1) {
      f(0, 0, n);
      return;
    }
    run_(chunks, [&](int c) {
      f(c, static_cast<int>(static_cast<long>(n) * c / chunks), static_cast<int>(static_cast<long>(n) * (c + 1) / chunks));
    });
  }

  // Cost = 1/2 E (as slam::EvaluateCost), summed per chunk in a fixed order.
  double Cost(const double R[9], const double t[3], const std::vector<Float3>& d) {
    Chunks(M_, match_chunks_, [&](int c, int b, int e) {
      double acc = 0;
      for (int m = b; m < e; ++m) {
        const MatchEdge& me = p_.matches[m];
        double x[3], r[3];
        kr::MatchPointResidual(me, R, t, d.data(), x, r);
        acc += kr::HuberCost(me.weight * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]), p_.huber_delta);
      }
      mpart_[c].v[27] = acc;
    });
    Chunks(N_, node_chunks_, [&](int c, int b, int e) {
      double acc = 0;
      for (int i = b; i < e; ++i) {
        const Float3 di = d[i];
        // ARAP: each edge appears at both ends; count it at the end with the smaller index.
        double arap = 0;
        for (int k = l_.arap_start[i]; k < l_.arap_start[i + 1]; ++k) {
          const int j = l_.arap_other[k];
          if (j < i) continue;
          const Float3 dj = d[j];
          const double x = di.x - dj.x, y = di.y - dj.y, z = di.z - dj.z;
          arap += l_.arap_w[k] * (x * x + y * y + z * z);
        }
        const Float3 a = p_.displacement_init[i];
        const double x = di.x - a.x, y = di.y - a.y, z = di.z - a.z;
        acc += p_.lambda * arap + p_.prior * (x * x + y * y + z * z);
      }
      npart_[c] = acc;
    });
    double e = 0;
    for (int c = 0; c < match_chunks_; ++c) e += mpart_[c].v[27];
    for (int c = 0; c < node_chunks_; ++c) e += npart_[c];
    return 0.5 * e;
  }

  // Residuals, IRLS weights, gradient, H_pp and the node blocks at the current state.
  void Linearise() {
    const double delta = p_.huber_delta;
    Chunks(M_, match_chunks_, [&](int c, int b, int e) {
      Partial& part = mpart_[c];
      std::fill(std::begin(part.v), std::end(part.v), 0.0);
      for (int m = b; m < e; ++m) {
        const MatchEdge& me = p_.matches[m];
        double* x = &x_[3 * m];
        double r[3];
        kr::MatchPointResidual(me, R_, t_, d_.data(), x, r);
        const double s = me.weight * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
        const double W = me.weight * kr::HuberWeight(s, delta);
        W_[m] = W;
        for (int k = 0; k < 3; ++k) wr_[3 * m + k] = W * r[k];
        kr::AccumulatePose(x, r, W, part.v, part.v + 6);
      }
    });
    std::fill(std::begin(gp_), std::end(gp_), 0.0);
    std::fill(std::begin(hpp_), std::end(hpp_), 0.0);
    for (int c = 0; c < match_chunks_; ++c) {
      for (int k = 0; k < 6; ++k) gp_[k] += mpart_[c].v[k];
      for (int k = 0; k < 21; ++k) hpp_[k] += mpart_[c].v[6 + k];
    }
    const double lam = p_.lambda, mu = p_.prior;
    Chunks(N_, node_chunks_, [&](int, int b, int e) {
      for (int i = b; i < e; ++i) {
        double g[3] = {0, 0, 0}, s[3] = {0, 0, 0}, q = 0, cc = 0;
        for (int k = l_.match_start[i]; k < l_.match_start[i + 1]; ++k) {
          const int m = l_.match_index[k];
          const double w = l_.match_w[k];
          const double ww = w * W_[m];
          for (int a = 0; a < 3; ++a) {
            g[a] -= w * wr_[3 * m + a];
            s[a] += ww * x_[3 * m + a];
          }
          q += ww;
          cc += w * ww;
        }
        const Float3 di = d_[i];
        for (int k = l_.arap_start[i]; k < l_.arap_start[i + 1]; ++k) {
          const Float3 dj = d_[l_.arap_other[k]];
          const double we = lam * l_.arap_w[k];
          g[0] += we * (static_cast<double>(di.x) - dj.x);
          g[1] += we * (static_cast<double>(di.y) - dj.y);
          g[2] += we * (static_cast<double>(di.z) - dj.z);
          cc += we;
        }
        const Float3 a = p_.displacement_init[i];
        g[0] += mu * (static_cast<double>(di.x) - a.x);
        g[1] += mu * (static_cast<double>(di.y) - a.y);
        g[2] += mu * (static_cast<double>(di.z) - a.z);
        cc += mu;
        for (int k = 0; k < 3; ++k) {
          g_[3 * i + k] = g[k];
          s_[3 * i + k] = s[k];
        }
        q_[i] = q;
        c_[i] = cc;
      }
    });
  }

  // Node part of H v (+ damping) from the per-match vectors u_m = W_m J_m v (already in u_), minus
  // the Schur pose correction B^T y (y null for the joint form), into out; returns v . out.
  double NodeProduct(const double* v, const double* y, double lambda, double* out) {
    const double lam = p_.lambda, mu = p_.prior;
    Chunks(N_, node_chunks_, [&](int c, int b, int e) {
      double dot = 0;
      for (int i = b; i < e; ++i) {
        double o[3] = {0, 0, 0};
        for (int k = l_.match_start[i]; k < l_.match_start[i + 1]; ++k) {
          const int m = l_.match_index[k];
          const double w = l_.match_w[k];
          for (int a = 0; a < 3; ++a) o[a] -= w * u_[3 * m + a];
        }
        if (y != nullptr) {
          // - (B^T y)_i = sum_m w_mi W_m J_p,m y = y_phi x s_i + q_i y_rho (s_i, q_i from Linearise).
          double c[3];
          kr::SchurCoupleT(&s_[3 * i], q_[i], y, c);
          for (int a = 0; a < 3; ++a) o[a] -= c[a];
        }
        const double* vi = v + 3 * i;
        for (int k = l_.arap_start[i]; k < l_.arap_start[i + 1]; ++k) {
          const double* vj = v + 3 * l_.arap_other[k];
          const double we = lam * l_.arap_w[k];
          for (int a = 0; a < 3; ++a) o[a] += we * (vi[a] - vj[a]);
        }
        const double diag = mu + lambda * ClampDiag(c_[i]);
        for (int a = 0; a < 3; ++a) {
          o[a] += diag * vi[a];
          out[3 * i + a] = o[a];
          dot += vi[a] * o[a];
        }
      }
      npart_[c] = dot;
    });
    double dot = 0;
    for (int c = 0; c < node_chunks_; ++c) dot += npart_[c];
    return dot;
  }

  // u_m = W_m (J_p xi - sum_k w_k v_k) (xi may be null: node part only); returns sum_m J_p^T u_m.
  void MatchProduct(const double* v, const double* xi, double t[6]) {
    Chunks(M_, match_chunks_, [&](int c, int b, int e) {
      double acc[6] = {0, 0, 0, 0, 0, 0};
      for (int m = b; m < e; ++m) {
        const MatchEdge& me = p_.matches[m];
        double a[3] = {0, 0, 0};
        if (xi != nullptr) kr::PoseApply(&x_[3 * m], xi, a);
        for (int k = 0; k < slam::kMaxEdgeNodes; ++k) {
          const int n = me.node[k];
          if (n < 0) continue;
          const double w = me.w[k];
          a[0] -= w * v[3 * n + 0];
          a[1] -= w * v[3 * n + 1];
          a[2] -= w * v[3 * n + 2];
        }
        const double W = W_[m];
        double* u = &u_[3 * m];
        for (int k = 0; k < 3; ++k) u[k] = W * a[k];
        double xu[3];
        kr::Cross(&x_[3 * m], u, xu);
        for (int k = 0; k < 3; ++k) {
          acc[k] += xu[k];
          acc[3 + k] += u[k];
        }
      }
      std::copy(acc, acc + 6, mpart_[c].v);
    });
    std::fill(t, t + 6, 0.0);
    for (int c = 0; c < match_chunks_; ++c)
      for (int k = 0; k < 6; ++k) t[k] += mpart_[c].v[k];
  }

  // Exact solve of the damped system (GnLinearSolver::kCholesky, refine_node_cholesky.hpp). With
  // C = K (x) I_3 the node block and B^T_i = [[s_i]_x, -q_i I_3] the coupling of node i with the pose,
  //   U = C^-1 (-g_d), X = C^-1 B^T,  (A - B X) delta_p = -g_p - B U,  delta_d = U - X delta_p.
  // Every entry of B^T is 0 or +-(one of s_x, s_y, s_z, q), so X needs only the four solves
  // K^-1 s_x, K^-1 s_y, K^-1 s_z, K^-1 q: one factor of K, 7 right-hand sides in all.
  // Leaves delta_d in px_ and zero in pr_ (no residual), delta_p in step_pose.
  bool SolveStepCholesky(double lambda, const double A[21], double step_pose[6]) {
    for (int i = 0; i < N_; ++i) kdiag_[i] = c_[i] + lambda * ClampDiag(c_[i]);
    if (!chol_->Factor(W_.data(), kdiag_.data())) return false;
    // Columns (column-major, N rows): 0-2 -g_d by axis; 3-5 s_x, s_y, s_z; 6 q.
    const std::size_t n = static_cast<std::size_t>(N_);
    double* Z = rhs_.data();
    double* basis = rhs_.data() + 7 * n;  // s_x, s_y, s_z, q before the solve
    for (std::size_t i = 0; i < n; ++i) {
      for (int a = 0; a < 3; ++a) Z[a * n + i] = -g_[3 * i + a];
      for (int c = 0; c < 3; ++c) Z[(3 + c) * n + i] = basis[c * n + i] = s_[3 * i + c];
      Z[6 * n + i] = basis[3 * n + i] = q_[i];
    }
    chol_->Solve(Z, 7);
    // B^T[a][k] = sign * basis[idx]: [s]_x rows (0, -s_z, s_y), (s_z, 0, -s_x), (-s_y, s_x, 0); -q I_3.
    static constexpr int kIdx[3][6] = {{-1, 2, 1, 3, -1, -1}, {2, -1, 0, -1, 3, -1}, {1, 0, -1, -1, -1, 3}};
    static constexpr double kSign[3][6] = {{0, -1, 1, -1, 0, 0}, {1, 0, -1, 0, -1, 0}, {-1, 1, 0, 0, 0, -1}};
    double G[4][4], H[4][3];  // basis_u . K^-1 basis_v, basis_u . U_a
    for (int u = 0; u < 4; ++u) {
      const double* bu = basis + u * n;
      for (int v = 0; v < 4; ++v) {
        const double* zv = Z + (3 + v) * n;
        double acc = 0;
        for (std::size_t i = 0; i < n; ++i) acc += bu[i] * zv[i];
        G[u][v] = acc;
      }
      for (int a = 0; a < 3; ++a) {
        const double* za = Z + a * n;
        double acc = 0;
        for (std::size_t i = 0; i < n; ++i) acc += bu[i] * za[i];
        H[u][a] = acc;
      }
    }
    double S[21], rhs[6];
    std::copy(A, A + 21, S);
    for (int k = 0; k < 6; ++k) {
      rhs[k] = -gp_[k];
      for (int a = 0; a < 3; ++a) {
        if (kIdx[a][k] < 0) continue;
        rhs[k] -= kSign[a][k] * H[kIdx[a][k]][a];
        for (int l = k; l < 6; ++l)
          if (kIdx[a][l] >= 0) S[kr::Sym6(k, l)] -= kSign[a][k] * kSign[a][l] * G[kIdx[a][k]][kIdx[a][l]];
      }
    }
    double L[36], Sinv[21];
    if (!kr::Cholesky6(S, L)) return false;
    kr::Inverse6(L, Sinv);
    kr::SymMul6(Sinv, rhs, step_pose);
    for (int a = 0; a < 3; ++a) {
      double coef[4] = {0, 0, 0, 0};  // delta_d_a = U_a - sum_l sign_al K^-1 basis_idx(a,l) delta_p_l
      for (int l = 0; l < 6; ++l)
        if (kIdx[a][l] >= 0) coef[kIdx[a][l]] += kSign[a][l] * step_pose[l];
      for (std::size_t i = 0; i < n; ++i) {
        double v = Z[a * n + i];
        for (int u = 0; u < 4; ++u) v -= coef[u] * Z[(3 + u) * n + i];
        px_[3 * i + a] = v;
        pr_[3 * i + a] = 0;
      }
    }
    return true;
  }

  // PCG on the damped system (or the exact solve, above); leaves the node step in px_[0, 3N) and the
  // pose step in step_pose.
  bool SolveStep(double lambda, double step_pose[6], double* pred, slam::SolveSummary* sum) {
    // A = H_pp + lambda D_p.
    double A[21];
    std::copy(hpp_, hpp_ + 21, A);
    for (int k = 0; k < 6; ++k) A[kr::Sym6(k, k)] += lambda * ClampDiag(hpp_[kr::Sym6(k, k)]);
    if (chol_ != nullptr) {
      if (!SolveStepCholesky(lambda, A, step_pose)) return false;
      *pred = PredictedDecrease(lambda, step_pose, px_.data(), pr_.data(), true);
      return true;
    }
    double L[36];
    if (!kr::Cholesky6(A, L)) return false;
    double Ainv[21];
    kr::Inverse6(L, Ainv);
    const bool schur = o_.pose_handling == slam::PoseHandling::kSchur;
    const int n3 = 3 * N_;
    const int nv = schur ? n3 : n3 + 6;
    // Right-hand side and node preconditioner.
    double y[6];
    kr::SymMul6(Ainv, gp_, y);
    bool ok = true;
    for (int i = 0; i < N_ && ok; ++i) {
      const double ci = c_[i] + lambda * ClampDiag(c_[i]);
      if (schur) {
        double bt[3];
        kr::SchurCoupleT(&s_[3 * i], q_[i], y, bt);
        for (int a = 0; a < 3; ++a) b_[3 * i + a] = -g_[3 * i + a] + bt[a];
        ok = kr::SchurNodeBlockInverse(ci, &s_[3 * i], q_[i], Ainv, &minv_[6 * i]);
      } else {
        for (int a = 0; a < 3; ++a) b_[3 * i + a] = -g_[3 * i + a];
        minv_[6 * i] = 1.0 / ci;
      }
    }
    if (!ok) return false;
    if (!schur)
      for (int k = 0; k < 6; ++k) b_[n3 + k] = -gp_[k];
    auto precond = [&](const double* r, double* z) {
      for (int i = 0; i < N_; ++i) {
        if (schur) {
          kr::SymMul3(&minv_[6 * i], r + 3 * i, z + 3 * i);
        } else {
          for (int a = 0; a < 3; ++a) z[3 * i + a] = minv_[6 * i] * r[3 * i + a];
        }
      }
      if (!schur) kr::SymMul6(Ainv, r + n3, z + n3);
    };
    // q = Op p; returns p . q.
    auto op = [&](const double* v, double* out) {
      double t[6];
      if (schur) {
        MatchProduct(v, nullptr, t);
        double yy[6];
        kr::SymMul6(Ainv, t, yy);
        return NodeProduct(v, yy, lambda, out);
      }
      MatchProduct(v, v + n3, t);
      double dot = NodeProduct(v, nullptr, lambda, out);
      for (int k = 0; k < 6; ++k) {
        out[n3 + k] = t[k] + lambda * ClampDiag(hpp_[kr::Sym6(k, k)]) * v[n3 + k];
        dot += v[n3 + k] * out[n3 + k];
      }
      return dot;
    };
    double* x = px_.data();
    double* r = pr_.data();
    double* z = pz_.data();
    double* pv = pp_.data();
    double* qv = pq_.data();
    std::fill(x, x + nv, 0.0);
    std::copy(b_.begin(), b_.begin() + nv, r);
    precond(r, z);
    double rz = 0;
    for (int k = 0; k < nv; ++k) rz += r[k] * z[k];
    const double rz0 = rz;
    std::copy(z, z + nv, pv);
    int iters = 0;
    if (rz0 > 0) {
      for (iters = 0; iters < o_.pcg_iterations;) {
        const double pq = op(pv, qv);
        ++iters;
        if (!(pq > 0)) break;
        const double alpha = rz / pq;
        for (int k = 0; k < nv; ++k) {
          x[k] += alpha * pv[k];
          r[k] -= alpha * qv[k];
        }
        precond(r, z);
        double rzn = 0;
        for (int k = 0; k < nv; ++k) rzn += r[k] * z[k];
        if (rzn <= o_.pcg_tolerance * o_.pcg_tolerance * rz0) break;
        const double beta = rzn / rz;
        rz = rzn;
        for (int k = 0; k < nv; ++k) pv[k] = z[k] + beta * pv[k];
      }
    }
    sum->pcg_iterations_total += iters;
    // Pose step: Schur back-substitution delta_p = A^-1 (-g_p - B delta_d); joint: from the vector.
    if (schur) {
      double bd[6];
      MatchProduct(x, nullptr, bd);
      double rhs[6];
      for (int k = 0; k < 6; ++k) rhs[k] = -gp_[k] - bd[k];
      kr::SymMul6(Ainv, rhs, step_pose);
    } else {
      std::copy(x + n3, x + n3 + 6, step_pose);
    }
    *pred = PredictedDecrease(lambda, step_pose, x, r, schur);
    return true;
  }

  // Predicted decrease of the quadratic model (undamped H):
  //   -(g.d + 1/2 d.H.d) = -1/2 g.d + 1/2 d.r + 1/2 lambda d.D.d, with r the linear solve's residual
  // (zero in the pose rows for the Schur form and everywhere for the exact solve).
  double PredictedDecrease(double lambda, const double step_pose[6], const double* x, const double* r,
                           bool schur) const {
    const int n3 = 3 * N_;
    double gd = 0, dr = 0, dDd = 0;
    for (int i = 0; i < n3; ++i) {
      gd += g_[i] * x[i];
      dr += x[i] * r[i];
      dDd += ClampDiag(c_[i / 3]) * x[i] * x[i];
    }
    for (int k = 0; k < 6; ++k) {
      gd += gp_[k] * step_pose[k];
      dDd += ClampDiag(hpp_[kr::Sym6(k, k)]) * step_pose[k] * step_pose[k];
      if (!schur) dr += x[n3 + k] * r[n3 + k];
    }
    return -0.5 * gd + 0.5 * dr + 0.5 * lambda * dDd;
  }

  const Runner& run_;
  const slam::RefineProblem& p_;
  const RefineLayout& l_;
  const slam::GnOptions& o_;
  NodeCholesky* chol_;  // null: PCG
  const int M_, N_;
  int match_chunks_ = 1, node_chunks_ = 1;
  double R_[9], t_[3];
  std::vector<Float3> d_, dtry_;
  std::vector<double> x_, wr_, W_, u_;
  std::vector<double> g_, c_, s_, q_, minv_;
  std::vector<double> px_, pr_, pz_, pp_, pq_, b_;
  std::vector<double> kdiag_, rhs_;  // the exact solve's K diagonal, right-hand sides and basis
  double gp_[6], hpp_[21];
  std::vector<Partial> mpart_;
  std::vector<double> npart_;
};

}  // namespace refine_detail

// Runs the whole solve; `run(chunks, f)` must call f(c) once for every c in [0, chunks). chol: the
// exact linear solver (o.linear_solver == kCholesky), else null.
template <typename Runner>
Status SolveRefineWith(const Runner& run, int threads, const slam::RefineProblem& p, const RefineLayout& layout,
                       const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary,
                       NodeCholesky* chol = nullptr) {
  refine_detail::Solver<Runner> solver(run, threads, p, layout, o, chol);
  return solver.Run(state, summary);
}

}  // namespace nrslam::backends::cpu
