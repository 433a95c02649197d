// Internal (CUDA only): the persistent solve kernel of the Gauss-Newton / PCG refinement solver
// and its Context-free host launcher (refine_cuda.cu wraps it; a stand-alone harness can include
// it with no other part of the library, defining PoolMallocAsync of device_pool.cuh itself).
//
// The whole Levenberg-Marquardt solve
// (linearisation, every PCG iteration, step evaluation, accept / reject) runs in ONE persistent
// kernel launch of a single thread block; passes over edges and nodes are separated by
// __syncthreads() and block reductions (warp shuffles, then one value per warp), so there is no
// per-iteration launch or host round trip. Inputs go up in one packed copy, the summary and the
// final state come back in one copy. Same arithmetic as the CPU oracle (refine_cpu.cpp), double
// precision, node displacements stored as float; sums are taken in a different order.
// Plain structs only (no Eigen in device code).
#pragma once

#include <cuda_runtime.h>

#include <cstring>
#include <vector>

#include "backends/cuda/device_pool.cuh"
#include "backends/cuda/pinned_staging.cuh"
#include "backends/refine_layout.hpp"
#include "kernels/refine_kernels.hpp"
#include "slam/gn_solver.hpp"

namespace nrslam::backends::cuda::refine_detail {

namespace kr = kernels::refine;
using slam::MatchEdge;

#ifndef NRSLAM_REFINE_CUDA_THREADS
#define NRSLAM_REFINE_CUDA_THREADS 512  // default threads of the one block (256, 512 or 1024)
#endif
constexpr int kDefaultThreads = NRSLAM_REFINE_CUDA_THREADS;
static_assert(kDefaultThreads == 256 || kDefaultThreads == 512 || kDefaultThreads == 1024,
              "NRSLAM_REFINE_CUDA_THREADS must be 256, 512 or 1024");
constexpr int kMaxReduce = 28;

struct Output {
  double R[9], t[3];
  double initial_cost, final_cost, final_lambda;
  int iterations, accepted, pcg_total, termination;  // termination: 0 max_it, 1 ftol, 2 gtol, 3 max_lambda
  int pad[4];
  // With Args::profile: thread 0's clock cycles per phase (kPhase*), for NRSLAM_REFINE_PROFILE.
  long long cycles[8];
};
enum Phase { kPhaseLinearise, kPhaseSetup, kPhaseMatchProduct, kPhaseNodeProduct, kPhaseUpdate, kPhaseStep, kPhases };

struct Args {
  const MatchEdge* matches;
  int M, N;
  const int* ms;
  const int* mi;
  const float* mw;
  const int* as;
  const int* ao;
  const float* aw;
  const Float3* dinit;
  Float3* d0;
  Float3* d1;
  Float3* dout;
  double *x, *u, *W;
  double *g, *c, *s, *q, *minv;
  double *px, *pr, *pz, *pp, *pq;
  double lam_arap, mu, delta;
  int max_it, pcg_it, schur;
  double pcg_tol, lam0, lam_min, lam_max, ftol, gtol;
  double R0[9], t0[3];
  Output* out;
  int smem_vectors;  // 1: the PCG vectors and u_m live in dynamic shared memory
  int profile;       // 1: time the phases (thread 0, clock64) into Output::cycles
  int tpn;           // threads per node in the node product: 1, 2 or 4 (adjacent lanes of a warp)
};

// Phase timer of thread 0 (a no-op unless profiling): Lap(k) books the cycles since the last lap.
struct PhaseClock {
  bool on;
  long long last = 0;
  long long cyc[kPhases] = {};
  __device__ explicit PhaseClock(bool profile) : on(profile && threadIdx.x == 0) {
    if (on) last = clock64();
  }
  __device__ void Lap(int k) {
    if (!on) return;
    const long long t = clock64();
    cyc[k] += t - last;
    last = t;
  }
};

template <int kThreads>
struct Shared {
  static constexpr int kWarps = kThreads / 32;
  double red[kWarps * kMaxReduce];
  double res[kMaxReduce];
  double R[9], t[3], Rn[9], tn[3];
  double gp[6], hpp[21], Ainv[21], step[6];
  double cost, new_cost, lambda, nu;
  int ok, accepted, stop;
};

__device__ __forceinline__ double ClampDiag(double v) { return fmin(fmax(v, 1e-6), 1e32); }

// Sums v[0..K) over the block; the result is in sh.res for every thread after the call. Warp
// shuffles, one value per warp and k in shared memory, then value k is summed by warp k % warps
// with shuffles (a fixed tree: the same order on every run).
template <int K, int kThreads>
__device__ void BlockSum(double (&v)[K], Shared<kThreads>& sh) {
  constexpr int kWarps = kThreads / 32;
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
#pragma unroll
  for (int k = 0; k < K; ++k)
    for (int off = 16; off > 0; off >>= 1) v[k] += __shfl_down_sync(0xffffffffu, v[k], off);
  if (lane == 0)
#pragma unroll
    for (int k = 0; k < K; ++k) sh.red[warp * K + k] = v[k];
  __syncthreads();
  for (int k = warp; k < K; k += kWarps) {
    double x = lane < kWarps ? sh.red[lane * K + k] : 0.0;
    for (int off = kWarps / 2; off > 0; off >>= 1) x += __shfl_down_sync(0xffffffffu, x, off);
    if (lane == 0) sh.res[k] = x;
  }
  __syncthreads();
}

template <int kThreads>
__device__ double BlockMax(double v, Shared<kThreads>& sh) {
  constexpr int kWarps = kThreads / 32;
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  for (int off = 16; off > 0; off >>= 1) v = fmax(v, __shfl_down_sync(0xffffffffu, v, off));
  if (lane == 0) sh.red[warp] = v;
  __syncthreads();
  if (threadIdx.x == 0) {
    double m = 0;
    for (int w = 0; w < kWarps; ++w) m = fmax(m, sh.red[w]);
    sh.res[0] = m;
  }
  __syncthreads();
  return sh.res[0];
}

template <int kThreads>
__device__ double Cost(const Args& a, const double* R, const double* t, const Float3* d, Shared<kThreads>& sh) {
  double acc[1] = {0};
  for (int m = threadIdx.x; m < a.M; m += kThreads) {
    const MatchEdge& me = a.matches[m];
    double x[3], r[3];
    kr::MatchPointResidual(me, R, t, d, x, r);
    acc[0] += kr::HuberCost(me.weight * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]), a.delta);
  }
  for (int i = threadIdx.x; i < a.N; i += kThreads) {
    const Float3 di = d[i];
    double arap = 0;
    for (int k = a.as[i]; k < a.as[i + 1]; ++k) {
      const int j = a.ao[k];
      if (j < i) continue;
      const Float3 dj = d[j];
      const double x = di.x - dj.x, y = di.y - dj.y, z = di.z - dj.z;
      arap += a.aw[k] * (x * x + y * y + z * z);
    }
    const Float3 p = a.dinit[i];
    const double x = di.x - p.x, y = di.y - p.y, z = di.z - p.z;
    acc[0] += a.lam_arap * arap + a.mu * (x * x + y * y + z * z);
  }
  BlockSum<1>(acc, sh);
  return 0.5 * sh.res[0];
}

// Returns max |g|.
template <int kThreads>
__device__ double Linearise(const Args& a, const Float3* d, Shared<kThreads>& sh) {
  double v[27];
#pragma unroll
  for (int k = 0; k < 27; ++k) v[k] = 0;
  for (int m = threadIdx.x; m < a.M; m += kThreads) {
    const MatchEdge& me = a.matches[m];
    double x[3], r[3];
    kr::MatchPointResidual(me, sh.R, sh.t, d, x, r);
    const double s = me.weight * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
    const double W = me.weight * kr::HuberWeight(s, a.delta);
    a.W[m] = W;
    for (int k = 0; k < 3; ++k) {
      a.x[3 * m + k] = x[k];
      a.u[3 * m + k] = W * r[k];
    }
    kr::AccumulatePose(x, r, W, v, v + 6);
  }
  BlockSum<27>(v, sh);
  if (threadIdx.x < 27) {
    if (threadIdx.x < 6)
      sh.gp[threadIdx.x] = sh.res[threadIdx.x];
    else
      sh.hpp[threadIdx.x - 6] = sh.res[threadIdx.x];
  }
  double gmax = 0;
  if (threadIdx.x == 0)
    for (int k = 0; k < 6; ++k) gmax = fmax(gmax, fabs(sh.res[k]));  // before the node loop
  for (int i = threadIdx.x; i < a.N; i += kThreads) {
    double g[3] = {0, 0, 0}, s[3] = {0, 0, 0}, q = 0, cc = 0;
    for (int k = a.ms[i]; k < a.ms[i + 1]; ++k) {
      const int m = a.mi[k];
      const double w = a.mw[k];
      const double ww = w * a.W[m];
      for (int c = 0; c < 3; ++c) {
        g[c] -= w * a.u[3 * m + c];
        s[c] += ww * a.x[3 * m + c];
      }
      q += ww;
      cc += w * ww;
    }
    const Float3 di = d[i];
    for (int k = a.as[i]; k < a.as[i + 1]; ++k) {
      const Float3 dj = d[a.ao[k]];
      const double we = a.lam_arap * a.aw[k];
      g[0] += we * (static_cast<double>(di.x) - dj.x);
      g[1] += we * (static_cast<double>(di.y) - dj.y);
      g[2] += we * (static_cast<double>(di.z) - dj.z);
      cc += we;
    }
    const Float3 p = a.dinit[i];
    g[0] += a.mu * (static_cast<double>(di.x) - p.x);
    g[1] += a.mu * (static_cast<double>(di.y) - p.y);
    g[2] += a.mu * (static_cast<double>(di.z) - p.z);
    cc += a.mu;
    for (int c = 0; c < 3; ++c) {
      a.g[3 * i + c] = g[c];
      a.s[3 * i + c] = s[c];
      gmax = fmax(gmax, fabs(g[c]));
    }
    a.q[i] = q;
    a.c[i] = cc;
  }
  return BlockMax(gmax, sh);
}

// u_m = W_m (J_p xi - sum w v) (xi null: node part only); sum_m J_p^T u_m into sh.res[0..6).
template <int kThreads>
__device__ void MatchProduct(const Args& a, const double* v, const double* xi, Shared<kThreads>& sh) {
  double acc[6] = {0, 0, 0, 0, 0, 0};
  for (int m = threadIdx.x; m < a.M; m += kThreads) {
    const MatchEdge& me = a.matches[m];
    const double* xm = a.x + 3 * m;
    double am[3] = {0, 0, 0};
    if (xi != nullptr) kr::PoseApply(xm, xi, am);
#pragma unroll
    for (int k = 0; k < slam::kMaxEdgeNodes; ++k) {
      const int n = me.node[k];
      if (n < 0) continue;
      const double w = me.w[k];
      am[0] -= w * v[3 * n + 0];
      am[1] -= w * v[3 * n + 1];
      am[2] -= w * v[3 * n + 2];
    }
    const double W = a.W[m];
    const double u[3] = {W * am[0], W * am[1], W * am[2]};
    a.u[3 * m + 0] = u[0];
    a.u[3 * m + 1] = u[1];
    a.u[3 * m + 2] = u[2];
    double xu[3];
    kr::Cross(xm, u, xu);
    for (int k = 0; k < 3; ++k) {
      acc[k] += xu[k];
      acc[3 + k] += u[k];
    }
  }
  BlockSum<6>(acc, sh);
}

// Node part of the damped H v from u (and the Schur pose correction y, or null); returns v . out
// (node part, this thread's share; the caller block-reduces it and adds the pose part). A node's
// match and ARAP entries are split over a.tpn adjacent lanes (its longest lists set the pass's
// latency), their partial sums combined by xor shuffles; the rounds are uniform over the block so
// that every lane of a warp takes part in the shuffles.
template <int kThreads>
__device__ double NodeProductLocal(const Args& a, const double* v, const double* y, double lambda, double* out) {
  const int tpn = a.tpn;
  const int sub = threadIdx.x & (tpn - 1);
  const int groups = kThreads / tpn;
  double dot = 0;
  for (int base = 0; base < a.N; base += groups) {
    const int i = base + static_cast<int>(threadIdx.x) / tpn;
    const bool valid = i < a.N;
    double o[3] = {0, 0, 0};
    if (valid) {
      for (int k = a.ms[i] + sub; k < a.ms[i + 1]; k += tpn) {
        const int m = a.mi[k];
        const double w = a.mw[k];
        for (int c = 0; c < 3; ++c) o[c] -= w * a.u[3 * m + c];
      }
      const double* vi = v + 3 * i;
      for (int k = a.as[i] + sub; k < a.as[i + 1]; k += tpn) {
        const double* vj = v + 3 * a.ao[k];
        const double we = a.lam_arap * a.aw[k];
        for (int c = 0; c < 3; ++c) o[c] += we * (vi[c] - vj[c]);
      }
    }
    for (int off = tpn / 2; off > 0; off >>= 1)
      for (int c = 0; c < 3; ++c) o[c] += __shfl_xor_sync(0xffffffffu, o[c], off);
    if (valid && sub == 0) {
      if (y != nullptr) {  // minus the Schur pose correction (B^T y)_i = s_i x y_phi - q_i y_rho
        double cc[3];
        kr::SchurCoupleT(a.s + 3 * i, a.q[i], y, cc);
        for (int c = 0; c < 3; ++c) o[c] -= cc[c];
      }
      const double* vi = v + 3 * i;
      const double diag = a.mu + lambda * ClampDiag(a.c[i]);
      for (int c = 0; c < 3; ++c) {
        o[c] += diag * vi[c];
        out[3 * i + c] = o[c];
        dot += vi[c] * o[c];
      }
    }
  }
  return dot;
}

template <int kThreads>
__global__ void __launch_bounds__(kThreads) GnSolveKernel(Args args) {
  __shared__ Shared<kThreads> sh;
  // The hot vectors (written and read every PCG iteration) are staged in shared memory when they
  // fit: global stores go to L2, so re-reading them from global memory costs an L2 round trip.
  extern __shared__ double smem_vectors[];
  __shared__ Args sa;
  if (threadIdx.x == 0) {
    sa = args;
    if (args.smem_vectors) {
      const int nvec = 3 * args.N + 6;
      double* p = smem_vectors;
      sa.px = p;
      sa.pr = p + nvec;
      sa.pz = p + 2 * nvec;
      sa.pp = p + 3 * nvec;
      sa.pq = p + 4 * nvec;
      sa.u = p + 5 * nvec;
    }
  }
  __syncthreads();
  const Args& a = sa;
  const int tid = threadIdx.x;
  const int N = a.N, n3 = 3 * N;
  const bool schur = a.schur != 0;
  const int nv = schur ? n3 : n3 + 6;
  if (tid == 0) {
    for (int k = 0; k < 9; ++k) sh.R[k] = a.R0[k];
    for (int k = 0; k < 3; ++k) sh.t[k] = a.t0[k];
    sh.lambda = a.lam0;
    sh.nu = 2;
    sh.stop = 0;
  }
  __syncthreads();
  Float3* dcur = a.d0;
  Float3* dtry = a.d1;
  PhaseClock clk(a.profile != 0);
  double cost = Cost(a, sh.R, sh.t, dcur, sh);
  const double initial_cost = cost;
  bool linearised = false;
  int termination = 0, it = 0, accepted_steps = 0, pcg_total = 0;
  for (; it < a.max_it; ++it) {
    if (!linearised) {
      const double gmax = Linearise(a, dcur, sh);
      clk.Lap(kPhaseLinearise);
      linearised = true;
      if (gmax <= a.gtol) {
        termination = 2;
        break;
      }
    }
    const double lambda = sh.lambda;
    // A = H_pp + lambda D_p, its inverse, y = A^-1 g_p (thread 0).
    if (tid == 0) {
      double A[21];
      for (int k = 0; k < 21; ++k) A[k] = sh.hpp[k];
      for (int k = 0; k < 6; ++k) A[kr::Sym6(k, k)] += lambda * ClampDiag(sh.hpp[kr::Sym6(k, k)]);
      double L[36];
      sh.ok = kr::Cholesky6(A, L) ? 1 : 0;
      if (sh.ok) kr::Inverse6(L, sh.Ainv);
    }
    __syncthreads();
    bool solved = sh.ok != 0;
    int iters = 0;
    if (solved) {
      double y[6];
      kr::SymMul6(sh.Ainv, sh.gp, y);
      // b, preconditioner, x = 0, r = b, z = M r, p = z; rz and failures.
      double v2[2] = {0, 0};
      for (int i = tid; i < N; i += kThreads) {
        const double ci = a.c[i] + lambda * ClampDiag(a.c[i]);
        double b[3], z[3];
        double* mv = a.minv + 6 * i;
        if (schur) {
          double bt[3];
          kr::SchurCoupleT(a.s + 3 * i, a.q[i], y, bt);
          for (int c = 0; c < 3; ++c) b[c] = -a.g[3 * i + c] + bt[c];
          if (!kr::SchurNodeBlockInverse(ci, a.s + 3 * i, a.q[i], sh.Ainv, mv)) v2[1] += 1;
          kr::SymMul3(mv, b, z);
        } else {
          for (int c = 0; c < 3; ++c) b[c] = -a.g[3 * i + c];
          mv[0] = 1.0 / ci;
          for (int c = 0; c < 3; ++c) z[c] = mv[0] * b[c];
        }
        for (int c = 0; c < 3; ++c) {
          a.px[3 * i + c] = 0;
          a.pr[3 * i + c] = b[c];
          a.pz[3 * i + c] = z[c];
          a.pp[3 * i + c] = z[c];
          v2[0] += b[c] * z[c];
        }
      }
      if (!schur && tid == 0) {
        double b[6], z[6];
        for (int k = 0; k < 6; ++k) b[k] = -sh.gp[k];
        kr::SymMul6(sh.Ainv, b, z);
        for (int k = 0; k < 6; ++k) {
          a.px[n3 + k] = 0;
          a.pr[n3 + k] = b[k];
          a.pz[n3 + k] = z[k];
          a.pp[n3 + k] = z[k];
          v2[0] += b[k] * z[k];
        }
      }
      BlockSum<2>(v2, sh);
      solved = sh.res[1] == 0;
      double rz = sh.res[0];
      const double rz0 = rz;
      const double tol2 = a.pcg_tol * a.pcg_tol * rz0;
      clk.Lap(kPhaseSetup);
      if (solved && rz0 > 0) {
        while (iters < a.pcg_it) {
          // q = Op p.
          double dot[1];
          if (schur) {
            MatchProduct(a, a.pp, nullptr, sh);
            clk.Lap(kPhaseMatchProduct);
            double t[6], yy[6];
            for (int k = 0; k < 6; ++k) t[k] = sh.res[k];
            kr::SymMul6(sh.Ainv, t, yy);
            dot[0] = NodeProductLocal<kThreads>(a, a.pp, yy, lambda, a.pq);
          } else {
            MatchProduct(a, a.pp, a.pp + n3, sh);
            double t[6];
            for (int k = 0; k < 6; ++k) t[k] = sh.res[k];
            dot[0] = NodeProductLocal<kThreads>(a, a.pp, nullptr, lambda, a.pq);
            if (tid == 0)
              for (int k = 0; k < 6; ++k) {
                const double o = t[k] + lambda * ClampDiag(sh.hpp[kr::Sym6(k, k)]) * a.pp[n3 + k];
                a.pq[n3 + k] = o;
                dot[0] += a.pp[n3 + k] * o;
              }
          }
          BlockSum<1>(dot, sh);
          clk.Lap(kPhaseNodeProduct);
          ++iters;
          const double pq = sh.res[0];
          if (!(pq > 0)) break;
          const double alpha = rz / pq;
          double rzl[1] = {0};
          for (int i = tid; i < N; i += kThreads) {
            double r[3], z[3];
            for (int c = 0; c < 3; ++c) {
              a.px[3 * i + c] += alpha * a.pp[3 * i + c];
              r[c] = a.pr[3 * i + c] - alpha * a.pq[3 * i + c];
              a.pr[3 * i + c] = r[c];
            }
            if (schur) {
              kr::SymMul3(a.minv + 6 * i, r, z);
            } else {
              for (int c = 0; c < 3; ++c) z[c] = a.minv[6 * i] * r[c];
            }
            for (int c = 0; c < 3; ++c) {
              a.pz[3 * i + c] = z[c];
              rzl[0] += r[c] * z[c];
            }
          }
          if (!schur && tid == 0) {
            double r[6], z[6];
            for (int k = 0; k < 6; ++k) {
              a.px[n3 + k] += alpha * a.pp[n3 + k];
              r[k] = a.pr[n3 + k] - alpha * a.pq[n3 + k];
              a.pr[n3 + k] = r[k];
            }
            kr::SymMul6(sh.Ainv, r, z);
            for (int k = 0; k < 6; ++k) {
              a.pz[n3 + k] = z[k];
              rzl[0] += r[k] * z[k];
            }
          }
          BlockSum<1>(rzl, sh);
          const double rzn = sh.res[0];
          if (rzn <= tol2) break;
          const double beta = rzn / rz;
          rz = rzn;
          for (int k = tid; k < nv; k += kThreads) a.pp[k] = a.pz[k] + beta * a.pp[k];
          __syncthreads();
          clk.Lap(kPhaseUpdate);
        }
      }
    }
    pcg_total += iters;
    clk.Lap(kPhaseUpdate);  // the last iteration's exit
    double new_cost = cost;
    bool accepted = false;
    if (solved) {
      // Pose step.
      double step[6];
      if (schur) {
        MatchProduct(a, a.px, nullptr, sh);
        double rhs[6];
        for (int k = 0; k < 6; ++k) rhs[k] = -sh.gp[k] - sh.res[k];
        kr::SymMul6(sh.Ainv, rhs, step);
      } else {
        for (int k = 0; k < 6; ++k) step[k] = a.px[n3 + k];
      }
      // Predicted decrease parts and the trial displacements.
      double v3[3] = {0, 0, 0};
      for (int i = tid; i < N; i += kThreads) {
        const double D = ClampDiag(a.c[i]);
        const Float3 di = dcur[i];
        const double* xi = a.px + 3 * i;
        for (int c = 0; c < 3; ++c) {
          v3[0] += a.g[3 * i + c] * xi[c];
          v3[1] += xi[c] * a.pr[3 * i + c];
          v3[2] += D * xi[c] * xi[c];
        }
        dtry[i] = {static_cast<float>(di.x + xi[0]), static_cast<float>(di.y + xi[1]), static_cast<float>(di.z + xi[2])};
      }
      if (tid == 0) {
        for (int k = 0; k < 6; ++k) {
          v3[0] += sh.gp[k] * step[k];
          v3[2] += ClampDiag(sh.hpp[kr::Sym6(k, k)]) * step[k] * step[k];
          if (!schur) v3[1] += a.px[n3 + k] * a.pr[n3 + k];
        }
        kr::ApplyPoseStep(sh.R, sh.t, step, sh.Rn, sh.tn);
      }
      BlockSum<3>(v3, sh);
      const double pred = -0.5 * sh.res[0] + 0.5 * sh.res[1] + 0.5 * lambda * sh.res[2];
      new_cost = Cost(a, sh.Rn, sh.tn, dtry, sh);
      accepted = isfinite(new_cost) && new_cost < cost;
      clk.Lap(kPhaseStep);
      if (accepted) {
        const double rho = pred > 0 ? (cost - new_cost) / pred : 0.0;
        const double tq = 2.0 * rho - 1.0;
        const double f = fmax(1.0 / 3.0, 1.0 - tq * tq * tq);
        __syncthreads();  // everyone has read sh.R / sh.Rn for this iteration
        if (tid == 0) {
          for (int k = 0; k < 9; ++k) sh.R[k] = sh.Rn[k];
          for (int k = 0; k < 3; ++k) sh.t[k] = sh.tn[k];
          sh.lambda = fmax(a.lam_min, lambda * f);
          sh.nu = 2;
        }
        __syncthreads();
        Float3* tmp = dcur;
        dcur = dtry;
        dtry = tmp;
        ++accepted_steps;
        const double rel = (cost - new_cost) / fmax(cost, 1e-300);
        cost = new_cost;
        linearised = false;
        if (rel <= a.ftol) {
          ++it;
          termination = 1;
          break;
        }
        continue;
      }
    }
    // Rejected (or not solvable): raise the damping.
    if (lambda >= a.lam_max) {
      ++it;
      termination = 3;
      break;
    }
    __syncthreads();
    if (tid == 0) {
      sh.lambda = fmin(a.lam_max, lambda * sh.nu);
      sh.nu *= 2;
    }
    __syncthreads();
  }
  for (int i = tid; i < N; i += kThreads) a.dout[i] = dcur[i];
  if (tid == 0) {
    Output& o = *a.out;
    for (int k = 0; k < 9; ++k) o.R[k] = sh.R[k];
    for (int k = 0; k < 3; ++k) o.t[k] = sh.t[k];
    o.initial_cost = initial_cost;
    o.final_cost = cost;
    o.final_lambda = sh.lambda;
    o.iterations = it;
    o.accepted = accepted_steps;
    o.pcg_total = pcg_total;
    o.termination = termination;
    for (int k = 0; k < 8; ++k) o.cycles[k] = k < kPhases ? clk.cyc[k] : 0;
  }
}

inline std::size_t Align(std::size_t v) { return (v + 255) & ~std::size_t(255); }

// Uploads, runs the solve kernel, downloads and synchronises `stream`. kernel_ms (optional) gets
// the kernel's own time from CUDA events.
inline cudaError_t RunRefineSolve(cudaStream_t stream, const slam::RefineProblem& p, const RefineLayout& l,
                                  const slam::GnOptions& o, slam::RefineState* state, slam::SolveSummary* summary,
                                  float* kernel_ms = nullptr, bool allow_smem = true, long long* phase_cycles = nullptr,
                                  int threads = kDefaultThreads, int tpn_limit = 4) {
  if (threads != 256 && threads != 512 && threads != 1024) return cudaErrorInvalidValue;
  const std::size_t M = p.matches.size(), N = static_cast<std::size_t>(p.num_nodes);
  const std::size_t nnz = l.match_index.size(), nnza = l.arap_other.size();
  // Packed layout: [inputs copied up | work | outputs copied down].
  std::size_t off = 0;
  auto take = [&](std::size_t bytes) {
    const std::size_t at = off;
    off = Align(off + bytes);
    return at;
  };
  const std::size_t o_match = take(M * sizeof(MatchEdge));
  const std::size_t o_ms = take((N + 1) * sizeof(int));
  const std::size_t o_mi = take(nnz * sizeof(int));
  const std::size_t o_mw = take(nnz * sizeof(float));
  const std::size_t o_as = take((N + 1) * sizeof(int));
  const std::size_t o_ao = take(nnza * sizeof(int));
  const std::size_t o_aw = take(nnza * sizeof(float));
  const std::size_t o_dinit = take(N * sizeof(Float3));
  const std::size_t o_d0 = take(N * sizeof(Float3));
  const std::size_t upload_bytes = off;
  const std::size_t o_d1 = take(N * sizeof(Float3));
  const std::size_t o_x = take(3 * M * sizeof(double));
  const std::size_t o_u = take(3 * M * sizeof(double));
  const std::size_t o_W = take(M * sizeof(double));
  const std::size_t o_g = take(3 * N * sizeof(double));
  const std::size_t o_c = take(N * sizeof(double));
  const std::size_t o_s = take(3 * N * sizeof(double));
  const std::size_t o_q = take(N * sizeof(double));
  const std::size_t o_minv = take(6 * N * sizeof(double));
  const std::size_t nvb = (3 * N + 6) * sizeof(double);
  const std::size_t o_px = take(nvb), o_pr = take(nvb), o_pz = take(nvb), o_pp = take(nvb), o_pq = take(nvb);
  const std::size_t o_out = take(sizeof(Output));
  const std::size_t o_dout = take(N * sizeof(Float3));
  const std::size_t total = off;
  const std::size_t download_bytes = o_dout + N * sizeof(Float3) - o_out;

  // Page-locked staging when it can be had (see pinned_staging.cuh), else pageable vectors.
  std::vector<unsigned char> up_pageable, down_pageable;
  unsigned char* up = PinnedUploadStage().Get(upload_bytes);
  if (up == nullptr) {
    up_pageable.resize(upload_bytes);
    up = up_pageable.data();
  }
  std::memset(up, 0, upload_bytes);
  auto put = [&](std::size_t at, const void* src, std::size_t bytes) {
    if (bytes) std::memcpy(up + at, src, bytes);
  };
  put(o_match, p.matches.data(), M * sizeof(MatchEdge));
  put(o_ms, l.match_start.data(), (N + 1) * sizeof(int));
  put(o_mi, l.match_index.data(), nnz * sizeof(int));
  put(o_mw, l.match_w.data(), nnz * sizeof(float));
  put(o_as, l.arap_start.data(), (N + 1) * sizeof(int));
  put(o_ao, l.arap_other.data(), nnza * sizeof(int));
  put(o_aw, l.arap_w.data(), nnza * sizeof(float));
  put(o_dinit, p.displacement_init.data(), N * sizeof(Float3));
  put(o_d0, state->d.data(), N * sizeof(Float3));

  unsigned char* dev = nullptr;
  cudaError_t e = PoolMallocAsync(reinterpret_cast<void**>(&dev), total, stream);
  if (e != cudaSuccess) return e;
  Args a{};
  a.matches = reinterpret_cast<const MatchEdge*>(dev + o_match);
  a.M = static_cast<int>(M);
  a.N = static_cast<int>(N);
  a.ms = reinterpret_cast<const int*>(dev + o_ms);
  a.mi = reinterpret_cast<const int*>(dev + o_mi);
  a.mw = reinterpret_cast<const float*>(dev + o_mw);
  a.as = reinterpret_cast<const int*>(dev + o_as);
  a.ao = reinterpret_cast<const int*>(dev + o_ao);
  a.aw = reinterpret_cast<const float*>(dev + o_aw);
  a.dinit = reinterpret_cast<const Float3*>(dev + o_dinit);
  a.d0 = reinterpret_cast<Float3*>(dev + o_d0);
  a.d1 = reinterpret_cast<Float3*>(dev + o_d1);
  a.dout = reinterpret_cast<Float3*>(dev + o_dout);
  a.x = reinterpret_cast<double*>(dev + o_x);
  a.u = reinterpret_cast<double*>(dev + o_u);
  a.W = reinterpret_cast<double*>(dev + o_W);
  a.g = reinterpret_cast<double*>(dev + o_g);
  a.c = reinterpret_cast<double*>(dev + o_c);
  a.s = reinterpret_cast<double*>(dev + o_s);
  a.q = reinterpret_cast<double*>(dev + o_q);
  a.minv = reinterpret_cast<double*>(dev + o_minv);
  a.px = reinterpret_cast<double*>(dev + o_px);
  a.pr = reinterpret_cast<double*>(dev + o_pr);
  a.pz = reinterpret_cast<double*>(dev + o_pz);
  a.pp = reinterpret_cast<double*>(dev + o_pp);
  a.pq = reinterpret_cast<double*>(dev + o_pq);
  a.lam_arap = p.lambda;
  a.mu = p.prior;
  a.delta = p.huber_delta;
  a.max_it = o.max_iterations;
  a.pcg_it = o.pcg_iterations;
  a.schur = o.pose_handling == slam::PoseHandling::kSchur ? 1 : 0;
  a.pcg_tol = o.pcg_tolerance;
  a.lam0 = o.initial_lambda;
  a.lam_min = o.min_lambda;
  a.lam_max = o.max_lambda;
  a.ftol = o.function_tolerance;
  a.gtol = o.gradient_tolerance;
  std::memcpy(a.R0, state->R, sizeof(a.R0));
  std::memcpy(a.t0, state->t, sizeof(a.t0));
  a.out = reinterpret_cast<Output*>(dev + o_out);
  a.profile = phase_cycles != nullptr ? 1 : 0;
  // Threads per node: as many as the block holds for every node at once (at most 4); tpn_limit
  // caps it (1 = one thread per node, the layout before the split).
  a.tpn = 1;
  while (a.tpn < 4 && a.tpn < tpn_limit && 2 * a.tpn * static_cast<long long>(N) <= threads) a.tpn *= 2;
  const std::size_t smem_bytes = (5 * (3 * N + 6) + 3 * M) * sizeof(double);
  a.smem_vectors = allow_smem && smem_bytes <= 200 * 1024 ? 1 : 0;
  const void* kernel = threads == 256   ? reinterpret_cast<const void*>(&GnSolveKernel<256>)
                       : threads == 1024 ? reinterpret_cast<const void*>(&GnSolveKernel<1024>)
                                         : reinterpret_cast<const void*>(&GnSolveKernel<512>);
  if (a.smem_vectors) {
    // Raised once per kernel, device and host thread to the largest size asked for (a host call
    // per solve otherwise; the attribute belongs to the device's context).
    thread_local int smem_set[16][3] = {};
    int device = 0;
    cudaGetDevice(&device);
    int unset = 0;
    int& set = device >= 0 && device < 16 ? smem_set[device][threads == 256 ? 0 : threads == 1024 ? 2 : 1] : unset;
    if (static_cast<int>(smem_bytes) > set) {
      e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem_bytes));
      if (e != cudaSuccess) {
        cudaFreeAsync(dev, stream);
        return e;
      }
      set = static_cast<int>(smem_bytes);
    }
  }

  unsigned char* down = PinnedDownloadStage().Get(download_bytes);
  if (down == nullptr) {
    down_pageable.resize(download_bytes);
    down = down_pageable.data();
  }
  cudaEvent_t ev[2] = {nullptr, nullptr};
  if (kernel_ms != nullptr) {
    cudaEventCreate(&ev[0]);
    cudaEventCreate(&ev[1]);
  }
  e = cudaMemcpyAsync(dev, up, upload_bytes, cudaMemcpyHostToDevice, stream);
  if (e == cudaSuccess) {
    if (ev[0]) cudaEventRecord(ev[0], stream);
    void* args[] = {&a};
    e = cudaLaunchKernel(kernel, dim3(1), dim3(threads), args, a.smem_vectors ? smem_bytes : 0, stream);
    if (ev[1]) cudaEventRecord(ev[1], stream);
  }
  if (e == cudaSuccess) e = cudaMemcpyAsync(down, dev + o_out, download_bytes, cudaMemcpyDeviceToHost, stream);
  cudaFreeAsync(dev, stream);
  if (e == cudaSuccess)
    e = cudaStreamSynchronize(stream);
  else
    cudaStreamSynchronize(stream);  // whatever was queued has read the staging buffers before they are reused
  if (ev[0]) {
    if (e == cudaSuccess) cudaEventElapsedTime(kernel_ms, ev[0], ev[1]);
    cudaEventDestroy(ev[0]);
    cudaEventDestroy(ev[1]);
  }
  if (e != cudaSuccess) return e;

  Output out;
  std::memcpy(&out, down, sizeof(Output));
  summary->initial_cost = out.initial_cost;
  summary->final_cost = out.final_cost;
  summary->final_lambda = out.final_lambda;
  summary->iterations = out.iterations;
  summary->accepted_steps = out.accepted;
  summary->pcg_iterations_total = out.pcg_total;
  static const char* const kTerm[] = {"max_iterations", "function_tolerance", "gradient_tolerance", "max_lambda"};
  summary->termination = kTerm[out.termination & 3];
  if (phase_cycles != nullptr)
    for (int k = 0; k < kPhases; ++k) phase_cycles[k] = out.cycles[k];
  std::memcpy(state->R, out.R, sizeof(out.R));
  std::memcpy(state->t, out.t, sizeof(out.t));
  std::memcpy(state->d.data(), down + (o_dout - o_out), N * sizeof(Float3));
  return cudaSuccess;
}

}  // namespace nrslam::backends::cuda::refine_detail
