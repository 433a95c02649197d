// CUDA backend of EMDQ: R1P trial scoring (one block per trial, the trials of a chunk in one
// launch); the neighbour graph (one warp per match and space, the host's kNN keys) and the whole EM
// loop in one launch, over a cooperative grid (a thread per match, one grid barrier per iteration)
// or, as the fallback, one persistent block (blending, residual, posterior and re-anchoring per
// match; reductions for sigma^2, gamma and the stopping rule; no host round trip between
// iterations); field queries as one kernel, a warp per query (k nearest by (d2, id) as the CPU
// kd-tree, then the shared blend). Each call uploads its inputs with one copy and downloads its
// results with one (Staged). Plain structs only; the element functions are the CPU backend's.
#include <cooperative_groups.h>
#include <cuda_runtime.h>
#include <math_constants.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"
#include "backends/cuda/pinned_staging.cuh"
#include "backends/emdq_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::emdq::cuda {
namespace {

namespace ke = kernels::emdq;

constexpr int kEmThreads = 1024;

cudaStream_t StreamOf(const Context& ctx) { return static_cast<cudaStream_t>(ctx.impl().stream); }

struct EmDevice {
  int n, m2, dims;
  const V3* x1;
  const V3* x2;
  const std::int32_t* nb_ids;
  const double* nb_w;
  double* p;
  double* p_prev;
  double* e2;
  Dq* dq0;
  Dq* dq1;
  double* mu0;
  double* mu1;
  double H2, a, sigma2, gamma, gamma_min, gamma_max, p_floor, stop_tol;
  int max_iter;
  bool authors, align;
  EmStats* stats;
  int* parity;  // 0: result in dq0/mu0, 1: in dq1/mu1
  // Fused path (RunR1pEm): the replay's verdict and initial gamma, read on the device; null otherwise.
  const struct R1pState* r1p;
};

// What R1pReplayKernel leaves for the host and for the kernels after it.
struct R1pState {
  R1pSummary s;
  double gamma;  // the EM's initial gamma, clamp(ratio)
};

// The fused path's EM starts from the replay's gamma and does nothing when the replay failed.
__device__ __forceinline__ bool EmSkipped(const EmDevice& a, double* gamma) {
  if (a.r1p == nullptr) return false;
  if (a.r1p->s.failed) return true;
  *gamma = a.r1p->gamma;
  return false;
}

__device__ double WarpSum(double v) {
  for (int o = 16; o > 0; o >>= 1) v += __shfl_down_sync(0xffffffffu, v, o);
  return v;
}

// Sums four values over the block; every thread gets the totals. Fixed order: deterministic.
__device__ void BlockSum4(double* v, double (*scratch)[32]) {
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  for (int k = 0; k < 4; ++k) v[k] = WarpSum(v[k]);
  if (lane == 0)
    for (int k = 0; k < 4; ++k) scratch[k][warp] = v[k];
  __syncthreads();
  if (warp == 0) {
    const int nw = (blockDim.x + 31) >> 5;
    for (int k = 0; k < 4; ++k) {
      double x = lane < nw ? scratch[k][lane] : 0.0;
      x = WarpSum(x);
      if (lane == 0) scratch[k][0] = x;
    }
  }
  __syncthreads();
  for (int k = 0; k < 4; ++k) v[k] = scratch[k][0];
  __syncthreads();
}

// The per-match EM step after the blend (o, m): residual of the warped x2 against x1, its
// posterior, and o re-anchored on the residual. Shared by the three EM kernels.
struct EmStep {
  double e2, p;
};
__device__ __forceinline__ EmStep EmResidual(const EmDevice& a, int i, Dq& o, double m, double sigma2, double c) {
  const V3 w = ke::Warp(o, a.x2[i]);
  const V3 e{a.x1[i].x - m * w.x, a.x1[i].y - m * w.y, a.x1[i].z - m * w.z};
  const double e2 = ke::Norm2(e);
  const double p = ke::Posterior(e2, sigma2, c, a.p_floor);
  ke::Reanchor(o, {e.x / m, e.y / m, e.z / m});
  return {e2, p};
}

// The terms of the iteration's sums for one match: p, p e2, |p - p_prev|, good.
__device__ __forceinline__ void EmTerms(const EmDevice& a, EmStep st, double p_prev, double* t) {
  t[0] = st.p;
  t[1] = st.p * st.e2;
  t[2] = fabs(st.p - p_prev);
  t[3] = (st.p > 0.5 && st.e2 < a.H2) ? 1.0 : 0.0;
}

// sigma^2 and gamma from the iteration's sums; true when the stopping rule holds.
__device__ __forceinline__ bool EmUpdate(const EmDevice& a, const double* acc, int iter, double* sigma2,
                                         double* gamma) {
  *sigma2 = fmax(acc[1] / fmax(acc[0], 1e-300), 1e-12 * a.H2);
  *gamma = fmin(fmax(acc[3] / a.n, a.gamma_min), a.gamma_max);
  return iter >= 2 && acc[2] / a.n < a.stop_tol;
}

__global__ void __launch_bounds__(kEmThreads) EmLoopKernel(EmDevice a) {
  __shared__ double scratch[4][32];
  double sigma2 = a.sigma2, gamma = a.gamma;
  if (EmSkipped(a, &gamma)) return;
  Dq* cur = a.dq0;
  Dq* nxt = a.dq1;
  double* mu_c = a.mu0;
  double* mu_n = a.mu1;
  int parity = 0;
  int iter = 1;
  bool converged = false;
  for (; iter <= a.max_iter; ++iter) {
    for (int i = threadIdx.x; i < a.n; i += blockDim.x) a.p_prev[i] = a.p[i];
    __syncthreads();
    const double c = OutlierTerm(a.a, sigma2, gamma, a.dims, a.authors);
    double acc[4] = {0, 0, 0, 0};  // sum p, sum p e2, sum |dp|, good
    for (int i = threadIdx.x; i < a.n; i += blockDim.x) {
      const std::size_t off = static_cast<std::size_t>(i) * a.m2;
      ke::BlendOne(a.nb_ids + off, a.nb_w + off, a.m2, a.p_prev, cur, mu_c, a.align, &nxt[i], &mu_n[i]);
      const EmStep st = EmResidual(a, i, nxt[i], mu_n[i], sigma2, c);
      a.e2[i] = st.e2;
      a.p[i] = st.p;
      double t[4];
      EmTerms(a, st, a.p_prev[i], t);
      for (int k = 0; k < 4; ++k) acc[k] += t[k];
    }
    BlockSum4(acc, scratch);
    const bool stop = EmUpdate(a, acc, iter, &sigma2, &gamma);
    Dq* t = cur;
    cur = nxt;
    nxt = t;
    double* tm = mu_c;
    mu_c = mu_n;
    mu_n = tm;
    parity ^= 1;
    if (stop) {
      converged = true;
      break;
    }
  }
  if (threadIdx.x == 0) {
    a.stats->iterations = iter <= a.max_iter ? iter : a.max_iter;
    a.stats->converged = converged;
    a.stats->sigma2 = sigma2;
    a.stats->gamma = gamma;
    *a.parity = parity;
  }
}

// The same EM loop over a cooperative grid: a thread per match (grid-stride), 32-thread blocks so
// that the matches of an iteration spread over many SMs (the blend's gathers are bound by one SM's
// load throughput in the single-block kernel), one grid-wide barrier per iteration. Posteriors and
// the per-match sums ping-pong between two buffers by iteration parity; after the barrier every
// block sums the per-match terms itself, in one fixed order (lane-strided, then a shuffle tree),
// so all blocks get the same sigma^2, gamma and stopping decision bit for bit.
constexpr int kEmCoopThreads = 32;

struct EmCoopDevice {
  EmDevice e;      // p: posteriors of even iterations' input, p_prev: the other buffer
  double* terms;   // 2 x 4n: per match p, p e2, |p - p_prev|, good; by iteration parity
};

// The buffers of iteration `iter` of the cooperative kernels (by parity: the input of odd
// iterations is dq0 / mu0 / p, of even ones dq1 / mu1 / p_prev).
struct EmPingPong {
  const Dq* cur;
  Dq* nxt;
  const double* mu_c;
  double* mu_n;
  const double* p_in;
  double* p_out;
  double* terms;
};
__device__ __forceinline__ EmPingPong EmBuffers(const EmCoopDevice& g, int iter) {
  const EmDevice& a = g.e;
  const bool in = ((iter - 1) & 1) != 0;
  return {in ? a.dq1 : a.dq0, in ? a.dq0 : a.dq1, in ? a.mu1 : a.mu0,        in ? a.mu0 : a.mu1,
          in ? a.p_prev : a.p, in ? a.p : a.p_prev, g.terms + (in ? 4 * static_cast<std::size_t>(a.n) : 0)};
}

__global__ void __launch_bounds__(kEmCoopThreads) EmCoopKernel(EmCoopDevice g) {
  const EmDevice& a = g.e;
  cooperative_groups::grid_group grid = cooperative_groups::this_grid();
  const int lane = threadIdx.x;
  const int stride = gridDim.x * blockDim.x;
  double sigma2 = a.sigma2, gamma = a.gamma;
  if (EmSkipped(a, &gamma)) return;  // every block alike: no barrier is left waiting
  int iter = 1;
  bool converged = false;
  for (; iter <= a.max_iter; ++iter) {
    const EmPingPong b = EmBuffers(g, iter);
    const double c = OutlierTerm(a.a, sigma2, gamma, a.dims, a.authors);
    for (int i = blockIdx.x * blockDim.x + lane; i < a.n; i += stride) {
      const std::size_t off = static_cast<std::size_t>(i) * a.m2;
      ke::BlendOne(a.nb_ids + off, a.nb_w + off, a.m2, b.p_in, b.cur, b.mu_c, a.align, &b.nxt[i], &b.mu_n[i]);
      const EmStep st = EmResidual(a, i, b.nxt[i], b.mu_n[i], sigma2, c);
      a.e2[i] = st.e2;
      b.p_out[i] = st.p;
      EmTerms(a, st, b.p_in[i], b.terms + 4 * static_cast<std::size_t>(i));
    }
    grid.sync();
    const double* terms = b.terms;
    double acc[4] = {0, 0, 0, 0};
    for (int i = lane; i < a.n; i += 32)
      for (int k = 0; k < 4; ++k) acc[k] += terms[4 * static_cast<std::size_t>(i) + k];
    for (int k = 0; k < 4; ++k) acc[k] = __shfl_sync(0xffffffffu, WarpSum(acc[k]), 0);
    if (EmUpdate(a, acc, iter, &sigma2, &gamma)) {
      converged = true;
      break;
    }
  }
  if (blockIdx.x == 0 && lane == 0) {
    const int last = converged ? iter : a.max_iter;
    a.stats->iterations = last;
    a.stats->converged = converged;
    a.stats->sigma2 = sigma2;
    a.stats->gamma = gamma;
    *a.parity = last & 1;  // dq/mu of the last iteration in dq1/mu1 when odd; its p in p_prev
  }
}

// The blend of one match by a whole warp: BlendOne's two passes (weight sum and the reference of
// largest weight, first slot on ties; then the sign-aligned weighted sums), with the slots split
// over the lanes and the partial sums combined by an xor butterfly, so every lane ends with the
// same totals. Only the order of the additions differs from BlendOne's (rounding level); the
// reference is the same slot.
__device__ void BlendWarp(const std::int32_t* ids, const double* kraw, int m2, const double* p, const Dq* dq,
                          const double* mu, bool align, Dq* out, double* out_mu) {
  const int lane = threadIdx.x & 31;
  double wsum = 0, wmax = -1;
  int kref = 0x7fffffff, ref = -1;
  for (int k = lane; k < m2; k += 32) {
    const int j = ids[k];
    if (j < 0) continue;
    const double w = p[j] * kraw[k];
    wsum += w;
    if (w > wmax) {  // slots ascend within a lane: the first of equal maxima is kept
      wmax = w;
      kref = k;
      ref = j;
    }
  }
  for (int o = 16; o > 0; o >>= 1) {
    wsum += __shfl_xor_sync(0xffffffffu, wsum, o);
    const double w2 = __shfl_xor_sync(0xffffffffu, wmax, o);
    const int k2 = __shfl_xor_sync(0xffffffffu, kref, o);
    const int r2 = __shfl_xor_sync(0xffffffffu, ref, o);
    if (w2 > wmax || (w2 == wmax && k2 < kref)) {
      wmax = w2;
      kref = k2;
      ref = r2;
    }
  }
  const double inv = 1.0 / (wsum + 1e-9);
  const bool test = align && ref >= 0;
  double r0[4] = {0, 0, 0, 0};
  if (test)
    for (int c = 0; c < 4; ++c) r0[c] = dq[ref].v[c];
  double m = 0, b[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  for (int k = lane; k < m2; k += 32) {
    const int j = ids[k];
    if (j < 0) continue;
    double w = p[j] * kraw[k] * inv;
    m += w * mu[j];
    const double* rj = dq[j].v;
    if (test && r0[0] * rj[0] + r0[1] * rj[1] + r0[2] * rj[2] + r0[3] * rj[3] < 0) w = -w;
#pragma unroll
    for (int c = 0; c < 8; ++c) b[c] += w * rj[c];
  }
  for (int o = 16; o > 0; o >>= 1) {
    m += __shfl_xor_sync(0xffffffffu, m, o);
#pragma unroll
    for (int c = 0; c < 8; ++c) b[c] += __shfl_xor_sync(0xffffffffu, b[c], o);
  }
  if (align) {
    const double nr = sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2] + b[3] * b[3]);
    if (nr > 0)
      for (int c = 0; c < 8; ++c) b[c] /= nr;
  }
  for (int c = 0; c < 8; ++c) out->v[c] = b[c];
  *out_mu = m;
}

// The EM loop over a cooperative grid with a WARP per match (grid-stride over matches): the blend's
// 2 x m2 gathers are spread over the lanes instead of being one thread's dependent chain. One grid
// barrier per iteration; then every block sums the per-match terms in one fixed order (warp t of
// the block sums term t, lane-strided, then a shuffle tree), so all blocks take the same decisions.
constexpr int kEmWarpThreads = 128;

__global__ void __launch_bounds__(kEmWarpThreads) EmWarpKernel(EmCoopDevice g) {
  const EmDevice& a = g.e;
  cooperative_groups::grid_group grid = cooperative_groups::this_grid();
  __shared__ double s_acc[4];
  const int lane = threadIdx.x & 31, wib = threadIdx.x >> 5;
  const int gw = blockIdx.x * (kEmWarpThreads / 32) + wib, nw = gridDim.x * (kEmWarpThreads / 32);
  double sigma2 = a.sigma2, gamma = a.gamma;
  if (EmSkipped(a, &gamma)) return;  // every block alike
  int iter = 1;
  bool converged = false;
  for (; iter <= a.max_iter; ++iter) {
    const EmPingPong b = EmBuffers(g, iter);
    const double c = OutlierTerm(a.a, sigma2, gamma, a.dims, a.authors);
    for (int i = gw; i < a.n; i += nw) {
      const std::size_t off = static_cast<std::size_t>(i) * a.m2;
      Dq o;
      double m;
      BlendWarp(a.nb_ids + off, a.nb_w + off, a.m2, b.p_in, b.cur, b.mu_c, a.align, &o, &m);
      const EmStep st = EmResidual(a, i, o, m, sigma2, c);
      if (lane == 0) {
        b.nxt[i] = o;
        b.mu_n[i] = m;
        a.e2[i] = st.e2;
        b.p_out[i] = st.p;
        EmTerms(a, st, b.p_in[i], b.terms + 4 * static_cast<std::size_t>(i));
      }
    }
    grid.sync();
    if (wib < 4) {
      double v = 0;
      for (int i = lane; i < a.n; i += 32) v += b.terms[4 * static_cast<std::size_t>(i) + wib];
      v = WarpSum(v);
      if (lane == 0) s_acc[wib] = v;
    }
    __syncthreads();
    const double acc[4] = {s_acc[0], s_acc[1], s_acc[2], s_acc[3]};
    __syncthreads();  // read before the next iteration writes s_acc
    if (EmUpdate(a, acc, iter, &sigma2, &gamma)) {
      converged = true;
      break;
    }
  }
  if (blockIdx.x == 0 && threadIdx.x == 0) {
    const int last = converged ? iter : a.max_iter;
    a.stats->iterations = last;
    a.stats->converged = converged;
    a.stats->sigma2 = sigma2;
    a.stats->gamma = gamma;
    *a.parity = last & 1;
  }
}

// Which EM kernel runs (NRSLAM_EMDQ_CUDA_EM): "warp" (default, EmWarpKernel), "thread" (EmCoopKernel,
// a thread per match) or "single" (EmLoopKernel); the single block also whenever the device cannot
// launch the cooperative grid (no cooperative launch, or the grid would not be co-resident).
enum class EmKernel { kWarp, kThread, kSingle };
EmKernel EmKernelWanted() {  // read per call (cheap), so that a test can switch it
  const char* v = std::getenv("NRSLAM_EMDQ_CUDA_EM");
  const std::string s = v ? v : "";
  if (s == "single") return EmKernel::kSingle;
  if (s == "thread") return EmKernel::kThread;
  return EmKernel::kWarp;
}

// Launches the EM loop on `s` (after the graph); returns whether a cooperative kernel ran (the
// posteriors then ping-pong between p and p_prev).
Status LaunchEm(cudaStream_t s, const EmDevice& d, double* terms, bool* coop) {
  *coop = false;
  const EmKernel want = EmKernelWanted();
  if (want != EmKernel::kSingle && d.n > 0) {
    int dev = 0, can = 0, sms = 0, per_sm = 0;
    const bool warp = want == EmKernel::kWarp;
    const int threads = warp ? kEmWarpThreads : kEmCoopThreads;
    const int per_block = warp ? kEmWarpThreads / 32 : kEmCoopThreads;  // matches per block and pass
    const void* fn = warp ? reinterpret_cast<const void*>(&EmWarpKernel) : reinterpret_cast<const void*>(&EmCoopKernel);
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaGetDevice(&dev));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaDeviceGetAttribute(&can, cudaDevAttrCooperativeLaunch, dev));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, dev));
    if (warp)
      NRSLAM_CUDA_RETURN_IF_ERROR(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, EmWarpKernel, threads, 0));
    else
      NRSLAM_CUDA_RETURN_IF_ERROR(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, EmCoopKernel, threads, 0));
    const long long want_blocks = (static_cast<long long>(d.n) + per_block - 1) / per_block;
    const long long fit = static_cast<long long>(sms) * per_sm;
    if (can && fit > 0) {
      EmCoopDevice g{d, terms};
      void* args[] = {&g};
      const unsigned blocks = static_cast<unsigned>(want_blocks < fit ? want_blocks : fit);
      NRSLAM_CUDA_RETURN_IF_ERROR(cudaLaunchCooperativeKernel(fn, dim3(blocks), dim3(threads), args, 0, s));
      *coop = true;
      return Status::Ok();
    }
  }
  EmLoopKernel<<<1, kEmThreads, 0, s>>>(d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

// ---- warp k-selection ---------------------------------------------------------------------------
// The k smallest of the keys (to_key(dist(j)), j) over the candidates j < n, by one whole warp (every
// lane calls it; k <= n): a radix select of the k-th key over bits [0, top_bit] (the bits above are
// 0 in every key; to_key must order as dist does), ties at the threshold taken in id order; it stops
// at the first bit where the keys matching the decided prefix are exactly the ones still needed. The
// lane of each winner calls emit(j, dist(j), slot), slots 0 .. k-1 in ascending id order.
template <typename Key, typename Dist, typename ToKey, typename Emit>
__device__ void WarpSmallestK(int n, int k, int top_bit, Dist dist, ToKey to_key, Emit emit) {
  const int lane = threadIdx.x & 31;
  const unsigned lower = (1u << lane) - 1u;  // lanes before this one
  Key prefix = 0, fixed = 0;  // bits of the k-th key decided so far
  int rank = k;               // its rank among the keys that match the prefix
  int matching = n;           // keys whose decided bits equal the prefix
  // Stops as soon as every key matching the prefix is among the k smallest (matching == rank):
  // the set is then decided by the top bits alone (for 3D distances at N = 500, k = 32: after 16
  // of the 63 bits on average, docs/emdq.md).
  for (int bit = top_bit; bit >= 0 && matching > rank; --bit) {
    const Key probe = Key(1) << bit;
    int zeros = 0;
    for (int base = 0; base < n; base += 32) {
      const int j = base + lane;
      bool z = false;
      if (j < n) {
        const Key key = to_key(dist(j));
        z = (key & fixed) == prefix && (key & probe) == 0;
      }
      zeros += __popc(__ballot_sync(0xffffffffu, z));
    }
    if (rank > zeros) {
      prefix |= probe;
      rank -= zeros;
      matching -= zeros;
    } else {
      matching = zeros;
    }
    fixed |= probe;
  }
  // Every key below the k-th, and the first `rank` keys equal to it.
  int out = 0, equal_taken = 0;
  for (int base = 0; base < n; base += 32) {
    const int j = base + lane;
    double d = 0;
    Key key = ~Key(0);
    if (j < n) {
      d = dist(j);
      key = to_key(d);
    }
    const bool less = j < n && (key & fixed) < prefix;
    const bool eq = j < n && (key & fixed) == prefix;
    const unsigned eq_mask = __ballot_sync(0xffffffffu, eq);
    const bool take = less || (eq && equal_taken + __popc(eq_mask & lower) < rank);
    const unsigned take_mask = __ballot_sync(0xffffffffu, take);
    if (take) emit(j, d, out + __popc(take_mask & lower));
    out += __popc(take_mask);
    equal_taken += __popc(eq_mask);
  }
}

// ---- neighbour graph on the device -------------------------------------------------------------
// One warp per (match, space): the m_nb smallest keys (float(d2) bits, id) among all n points, the
// key order of the host grid kNN, so the same neighbour sets. d2 is the host's double sum, rounded
// step by step without contraction (__dmul_rn / __dadd_rn), so the keys are the host's bit for bit.
// The k-th key is found by a radix select over the 32 float bits (one ballot per candidate and
// bit), ties at the threshold taken in id order; the slots are written in ascending id order.
constexpr int kKnnWarps = 4;

struct KnnDevice {
  int n, m_nb, m2;
  const V3* x1;
  const V3* x2;
  double beta;
  bool leave_one_out, weight_by_mask;
  const std::uint8_t* mask;
  std::int32_t* ids;
  double* w;
  const R1pState* r1p;  // fused path: nothing to do when the replay failed; null otherwise
};

__device__ __forceinline__ double D2Exact(const V3& a, const V3& b) {
  const double dx = __dadd_rn(a.x, -b.x), dy = __dadd_rn(a.y, -b.y), dz = __dadd_rn(a.z, -b.z);
  return __dadd_rn(__dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy)), __dmul_rn(dz, dz));
}

__global__ void __launch_bounds__(32 * kKnnWarps) KnnGraphKernel(KnnDevice a) {
  const int task = blockIdx.x * kKnnWarps + (threadIdx.x >> 5);
  if (task >= 2 * a.n) return;  // whole warps leave together
  if (a.r1p != nullptr && a.r1p->s.failed) return;
  const int i = task >> 1, space = task & 1;
  const V3* P = space == 0 ? a.x1 : a.x2;
  const V3 q = P[i];
  const std::size_t row = static_cast<std::size_t>(i) * a.m2 + static_cast<std::size_t>(space) * a.m_nb;
  WarpSmallestK<unsigned>(
      a.n, a.m_nb, 31, [&](int j) { return D2Exact(q, P[j]); },
      [](double d2) { return __float_as_uint(__double2float_rn(d2)); },
      [&](int j, double d2, int slot) {
        double w = 0.0;  // self, leave-one-out
        if (j != i || !a.leave_one_out) {
          w = exp(-a.beta * d2) + 1e-8;
          if (a.weight_by_mask) w *= a.mask[j] + 0.1;
        }
        a.ids[row + slot] = j;
        a.w[row + slot] = w;
      });
}

constexpr int kR1pThreads = 256;

// Sums K values over the block (any K <= 16); every thread gets the totals.
template <int K>
__device__ void BlockSumK(double* v, double (*scratch)[32]) {
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  for (int k = 0; k < K; ++k) v[k] = WarpSum(v[k]);
  if (lane == 0)
    for (int k = 0; k < K; ++k) scratch[k][warp] = v[k];
  __syncthreads();
  if (warp == 0) {
    const int nw = (blockDim.x + 31) >> 5;
    for (int k = 0; k < K; ++k) {
      double x = lane < nw ? scratch[k][lane] : 0.0;
      x = WarpSum(x);
      if (lane == 0) scratch[k][0] = x;
    }
  }
  __syncthreads();
  for (int k = 0; k < K; ++k) v[k] = scratch[k][0];
  __syncthreads();
}

struct R1pDevice {
  int n, dims, irls;
  const V3* x1;
  const V3* x2;
  const std::int32_t* anchors;
  double H;
  double kappa;            // distance-relative tolerance (0 = off)
  double support_radius2;  // local support window (0 = all matches)
  double* R;
  double* mu;
  int* local;
  int* count;
  double* score;
  double* dist;
};

__global__ void __launch_bounds__(kR1pThreads) R1pTrialsKernel(R1pDevice a) {
  __shared__ double scratch[11][32];
  __shared__ double Rs[9];
  __shared__ double ms;
  const int k = blockIdx.x;
  const int b = a.anchors[k];
  const V3 xb1 = a.x1[b], xb2 = a.x2[b];
  double* dist = a.dist + static_cast<std::size_t>(k) * a.n;
  if (threadIdx.x == 0) {
    for (int i = 0; i < 9; ++i) Rs[i] = (i % 4 == 0) ? 1.0 : 0.0;
    ms = 1.0;
  }
  __syncthreads();
  for (int it = 0; it < a.irls; ++it) {
    double R[9];
    for (int i = 0; i < 9; ++i) R[i] = Rs[i];
    const double m = ms;
    double acc[11] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};  // A (9), num, den
    for (int j = threadIdx.x; j < a.n; j += blockDim.x) {
      const V3 s1 = ke::Sub(a.x1[j], xb1), s2 = ke::Sub(a.x2[j], xb2);
      if (a.support_radius2 > 0 && !(ke::Norm2(s2) < a.support_radius2)) {
        dist[j] = 1e8;  // outside the support window: neither fitted nor counted (as the CPU)
        continue;
      }
      const V3 rs{R[0] * s2.x + R[1] * s2.y + R[2] * s2.z, R[3] * s2.x + R[4] * s2.y + R[5] * s2.z,
                  R[6] * s2.x + R[7] * s2.y + R[8] * s2.z};
      const V3 e{s1.x - m * rs.x, s1.y - m * rs.y, s1.z - m * rs.z};
      double d = sqrt(ke::Norm2(e));
      if (a.kappa > 0) d *= a.H / (a.H + a.kappa * sqrt(ke::Norm2(s2)));
      dist[j] = d;
      const double w = d > 0 ? fmin(fmax(a.H / d, 1e-8), 1.0) : 1.0;
      const double w2 = w * w;
      const double p1[3] = {s1.x, s1.y, s1.z}, p2[3] = {s2.x, s2.y, s2.z};
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) acc[r * 3 + c] += w2 * p1[r] * p2[c];
      acc[9] += w2 * ke::Norm2(s1);
      acc[10] += w2 * ke::Norm2(s2);
    }
    BlockSumK<11>(acc, scratch);
    if (threadIdx.x == 0) {
      double Rn[9];
      if (a.dims == 2)
        ke::FitRotation2D(acc, Rn);
      else
        ke::FitRotationHorn(acc, Rn);
      for (int i = 0; i < 9; ++i) Rs[i] = Rn[i];
      ms = acc[10] > 0 ? sqrt(acc[9] / acc[10]) : 1.0;
    }
    __syncthreads();
  }
  double cs[3] = {0, 0, 0};
  const double H2 = a.H * a.H;
  for (int j = threadIdx.x; j < a.n; j += blockDim.x) {
    const double d = dist[j];
    cs[0] += d < a.H ? 1.0 : 0.0;
    cs[1] += exp(-d * d / (2 * H2));
    if (a.support_radius2 > 0) cs[2] += ke::Norm2(ke::Sub(a.x2[j], xb2)) < a.support_radius2 ? 1.0 : 0.0;
  }
  BlockSumK<3>(cs, scratch);
  if (threadIdx.x == 0) {
    for (int i = 0; i < 9; ++i) a.R[k * 9 + i] = Rs[i];
    a.mu[k] = ms;
    a.count[k] = static_cast<int>(cs[0] + 0.5);
    a.score[k] = cs[1];
    a.local[k] = a.support_radius2 > 0 ? static_cast<int>(cs[2] + 0.5) : a.n;
  }
}

// ---- R1P accept / stop rule on the device (fused path) ----------------------------------------
// The host loop of emdq.cpp (Stage A, device-scored trials) replayed by one block: thread 0 takes
// each trial's decision (already in the consensus, stop rule, scale and support checks; the trial's
// dual quaternion from its R, mu and anchor), the block applies an accepted trial to every match and
// counts the mask, thread 0 updates the ratio and the stopping trial count. The arithmetic is the
// host's, without FMA contraction where the host has none (the stop count's division by log(qf)
// uses the device log, within an ulp of the host's). Then the initial posteriors for the EM.
constexpr int kReplayThreads = 1024;
constexpr double kBigDistanceDevice = 1e8;  // emdq.cpp's kBigDistance

struct ReplayDevice {
  int n, T, dims;
  const V3* x1;
  const V3* x2;
  const std::int32_t* anchors;
  const double* R;
  const double* mu_t;
  const int* count;
  const double* score;
  const int* local;
  const double* dist;
  double H;
  bool window;  // the local support window is on (support_radius2 > 0)
  int min_inliers, min_local;
  bool check_scale;
  double min_scale, max_scale, log_fail, min_ratio;
  double H2, a, gamma_min, gamma_max, p_floor;
  bool authors;
  std::uint8_t* mask;
  double* best_d;
  double* consensus;
  Dq* dq;
  double* mu;
  double* p;
  R1pState* state;
};

__global__ void __launch_bounds__(kReplayThreads) R1pReplayKernel(ReplayDevice r) {
  __shared__ int s_action[2];  // by trial parity: 0 apply, 1 skip, 2 stop
  __shared__ double s_trial[8], s_m, s_score, s_stop_t, s_ratio;
  __shared__ int s_count, s_scored, s_rej_scale, s_rej_count;
  const int tid = threadIdx.x;
  for (int i = tid; i < r.n; i += blockDim.x) {
    r.mask[i] = 0;
    r.best_d[i] = kBigDistanceDevice;
    r.consensus[i] = 1.0;
    r.mu[i] = 1.0;
    r.dq[i] = Dq{};
  }
  if (tid == 0) {
    s_stop_t = CUDART_INF;
    s_ratio = 0;
    s_scored = s_rej_scale = s_rej_count = 0;
  }
  __syncthreads();
  for (int k = 0; k < r.T; ++k) {
    const double* dk = r.dist + static_cast<std::size_t>(k) * r.n;
    // This thread's first distance of the trial, loaded while thread 0 decides.
    const double d_first = tid < r.n ? dk[tid] : 0.0;
    if (tid == 0) {
      const int b = r.anchors[k];
      int act = 1;
      if (!r.mask[b]) {
        if (s_stop_t < k) {
          act = 2;
        } else {
          ++s_scored;
          const double m = r.mu_t[k];
          const int n_req =
              r.window ? min(r.min_inliers,
                             max(r.min_local, static_cast<int>(ceil(double(r.min_inliers) * r.local[k] / r.n - 1e-9))))
                       : r.min_inliers;
          if (r.check_scale && (m < r.min_scale || m > r.max_scale)) {
            ++s_rej_scale;
          } else if (!isfinite(m) || m <= 0) {
            ++s_rej_scale;
          } else if (r.count[k] < n_req) {
            ++s_rej_count;
          } else {
            const double* R = r.R + 9 * static_cast<std::size_t>(k);
            double q[4];
            ke::QuatFromRotation(R, q);
            const V3 x2b = r.x2[b], x1b = r.x1[b];
            // Rot(R, x2b) and x1b / m - Rot, each product and sum rounded as on the host.
            const V3 rx{__dadd_rn(__dadd_rn(__dmul_rn(R[0], x2b.x), __dmul_rn(R[1], x2b.y)), __dmul_rn(R[2], x2b.z)),
                        __dadd_rn(__dadd_rn(__dmul_rn(R[3], x2b.x), __dmul_rn(R[4], x2b.y)), __dmul_rn(R[5], x2b.z)),
                        __dadd_rn(__dadd_rn(__dmul_rn(R[6], x2b.x), __dmul_rn(R[7], x2b.y)), __dmul_rn(R[8], x2b.z))};
            const V3 t{x1b.x / m - rx.x, x1b.y / m - rx.y, x1b.z / m - rx.z};
            const Dq trial = ke::DqFromRt(q, t);
            for (int c = 0; c < 8; ++c) s_trial[c] = trial.v[c];
            s_m = m;
            s_score = r.score[k];
            act = 0;
          }
        }
      }
      s_action[k & 1] = act;
      s_count = 0;
    }
    __syncthreads();
    const int act = s_action[k & 1];
    if (act == 2) break;
    if (act == 1) continue;
    int c = 0;
    for (int j = tid; j < r.n; j += blockDim.x) {
      const double d = j == tid ? d_first : dk[j];
      if (d < r.H && d < r.best_d[j]) {
        for (int e = 0; e < 8; ++e) r.dq[j].v[e] = s_trial[e];
        r.mu[j] = s_m;
        r.best_d[j] = d;
        r.mask[j] = 1;
        r.consensus[j] = s_score;
      }
      c += r.mask[j];
    }
    if (c) atomicAdd(&s_count, c);
    __syncthreads();
    if (tid == 0) {
      s_ratio = static_cast<double>(s_count) / r.n;
      const double denom = __dadd_rn(__dmul_rn(1.0 - s_ratio, static_cast<double>(r.n)), 1e-8);
      const double qf = fmax(0.01, 1.0 - r.min_inliers / denom);
      s_stop_t = r.log_fail / log(qf);
    }
    __syncthreads();
  }
  __syncthreads();
  if (tid == 0) s_count = 0;
  __syncthreads();
  int c = 0;
  for (int j = tid; j < r.n; j += blockDim.x) c += r.mask[j];
  if (c) atomicAdd(&s_count, c);
  __syncthreads();
  const double ratio = s_ratio;
  const int num = s_count;
  const bool failed = ratio < r.min_ratio || num == 0;
  const double gamma = fmin(fmax(ratio, r.gamma_min), r.gamma_max);
  if (tid == 0) {
    R1pState& st = *r.state;
    st.s.scored = s_scored;
    st.s.rejected_scale = s_rej_scale;
    st.s.rejected_count = s_rej_count;
    st.s.num_inliers = num;
    st.s.ratio = ratio;
    st.s.failed = failed ? 1 : 0;
    st.gamma = gamma;
  }
  if (failed) return;
  // Initial posteriors (sigma^2 = H^2); the authors' C++ uses a * sigma^2 as the normaliser here.
  const double two_pi_s2 = 6.283185307179586 * r.H2;
  const double norm = r.authors ? r.H2 : (r.dims == 3 ? two_pi_s2 * sqrt(two_pi_s2) : two_pi_s2);
  const double cterm = r.a * norm * (1 - gamma) / gamma;
  for (int i = tid; i < r.n; i += blockDim.x) {
    const double bd = r.best_d[i];
    const double g0 = exp(-bd * bd / (2 * r.H2));
    r.p[i] = fmax(r.p_floor, g0 / (g0 + cterm) * r.consensus[i]);
  }
}

// Keeps the k smallest (d2, id) pairs in ascending order (ties by id).
struct FieldDevice {
  std::size_t nq;
  const V3* q;
  int ni;
  const V3* x2i;
  const std::int32_t* inl_ids;
  int n;
  const V3* x2;
  const Dq* dq;
  const double* mu;
  const double* e2;
  int dims, kf, ku;
  double beta2, unc_mult, unc_len2;
  bool align;
  V3* ox;
  Dq* odq;
  double* omu;
  double* ounc;
};

// One warp per query (the per-thread insertion lists of before spilled to local memory and kept
// a few SMs busy). The k nearest of a candidate set by (d2, id), as InsertSorted / the CPU kd-tree:
// radix select of the k-th key over the 64 bits of d2 (non-negative doubles order as their bits),
// ties at the threshold taken in id order, then the <= 64 winners ranked into ascending order in
// shared memory.
constexpr int kFieldWarps = 4;

__device__ int WarpKnn(const V3* pts, int n, V3 q, int dims, int k, double* dd, std::int32_t* ids) {
  const int lane = threadIdx.x & 31;
  k = min(k, n);
  if (k <= 0) return 0;
  // The winners in id order into per-warp scratch, then ranked into dd / ids.
  __shared__ double sd[kFieldWarps][kMaxFieldK];
  __shared__ std::int32_t si[kFieldWarps][kMaxFieldK];
  const int w = (threadIdx.x >> 5);
  WarpSmallestK<unsigned long long>(
      n, k, 62, [&](int j) { return ke::Dist2(pts[j], q, dims); },  // bit 63 (sign) is 0 for every d2
      [](double d2) { return static_cast<unsigned long long>(__double_as_longlong(d2)); },
      [&](int j, double d2, int slot) {
        sd[w][slot] = d2;
        si[w][slot] = j;
      });
  __syncwarp();
  for (int t = lane; t < k; t += 32) {
    const double d = sd[w][t];
    const std::int32_t id = si[w][t];
    int r = 0;
    for (int u = 0; u < k; ++u) r += sd[w][u] < d || (sd[w][u] == d && si[w][u] < id);
    dd[r] = d;
    ids[r] = id;
  }
  __syncwarp();
  return k;
}

__global__ void __launch_bounds__(32 * kFieldWarps) FieldKernel(FieldDevice a) {
  __shared__ double dd[kFieldWarps][kMaxFieldK];
  __shared__ std::int32_t ids[kFieldWarps][kMaxFieldK];
  const int lane = threadIdx.x & 31, w = threadIdx.x >> 5;
  const std::size_t t = blockIdx.x * static_cast<std::size_t>(kFieldWarps) + w;
  if (t >= a.nq) return;  // whole warps leave together
  const V3 q = a.q[t];
  int c = WarpKnn(a.x2i, a.ni, q, a.dims, a.kf, dd[w], ids[w]);
  if (lane == 0) ke::FieldBlend(q, ids[w], dd[w], c, a.inl_ids, a.dq, a.mu, a.beta2, a.align, &a.ox[t], &a.odq[t], &a.omu[t]);
  __syncwarp();
  c = WarpKnn(a.x2, a.n, q, a.dims, a.ku, dd[w], ids[w]);
  if (lane == 0) a.ounc[t] = ke::FieldUncertainty(ids[w], dd[w], c, a.e2, a.unc_mult, a.unc_len2);
}

// One device block per call: its inputs packed into one host buffer and uploaded with one copy,
// its outputs downloaded with one copy and scattered on the host. A copy to pageable host memory
// waits for the stream and returns when done, so one copy instead of one per array saves a round
// trip each; the inputs' copy returns once the driver has staged them.
class Staged {
 public:
  explicit Staged(cudaStream_t s) : s_(s) {}
  ~Staged() {
    if (!dev_) return;
    if (!synced_) cudaStreamSynchronize(s_);  // an error path: the upload may still read in_stage_
    cudaFreeAsync(dev_, s_);
  }
  Staged(const Staged&) = delete;
  Staged& operator=(const Staged&) = delete;
  // Reserve space (before Allocate); return offsets for Ptr.
  template <typename T>
  std::size_t In(const T* host, std::size_t count) {
    const std::size_t off = Reserve(count * sizeof(T));
    ins_.push_back({off, const_cast<T*>(host), count * sizeof(T)});
    return off;
  }
  template <typename T>
  std::size_t Out(T* host, std::size_t count) {
    const std::size_t off = Reserve(count * sizeof(T));
    outs_.push_back({off, host, count * sizeof(T)});
    return off;
  }
  template <typename T>
  std::size_t InOut(const T* in, T* out, std::size_t count) {
    const std::size_t off = Reserve(count * sizeof(T));
    ins_.push_back({off, const_cast<T*>(in), count * sizeof(T)});
    outs_.push_back({off, out, count * sizeof(T)});
    return off;
  }
  template <typename T>
  std::size_t Tmp(std::size_t count) {
    return Reserve(count * sizeof(T));
  }
  // Allocates the block and uploads every input with one copy.
  cudaError_t Allocate() {
    cudaError_t e = ::nrslam::backends::cuda::PoolMallocAsync(&dev_, bytes_ > 0 ? bytes_ : 16, s_);
    if (e != cudaSuccess) {
      dev_ = nullptr;
      return e;
    }
    std::size_t lo = bytes_, hi = 0;
    for (const Piece& in : ins_)
      if (in.bytes > 0) {
        lo = std::min(lo, in.off);
        hi = std::max(hi, in.off + in.bytes);
      }
    if (hi <= lo) return cudaSuccess;
    // Page-locked staging (the thread's buffer; pageable memory if none can be had), read by the
    // copy until Download's synchronisation.
    unsigned char* stage = ::nrslam::backends::cuda::PinnedUploadStage().Get(hi - lo);
    if (stage == nullptr) {
      in_stage_.assign(hi - lo, 0);
      stage = in_stage_.data();
    }
    for (const Piece& in : ins_)
      if (in.bytes > 0) std::memcpy(stage + (in.off - lo), in.host, in.bytes);
    return cudaMemcpyAsync(static_cast<char*>(dev_) + lo, stage, hi - lo, cudaMemcpyHostToDevice, s_);
  }
  template <typename T>
  T* Ptr(std::size_t off) const {
    return reinterpret_cast<T*>(static_cast<char*>(dev_) + off);
  }
  // Downloads [lo, hi) of the block, every output, with one copy; the outputs are written on return.
  cudaError_t Download() {
    std::size_t lo = bytes_, hi = 0;
    for (const Piece& o : outs_)
      if (o.bytes > 0) {
        lo = std::min(lo, o.off);
        hi = std::max(hi, o.off + o.bytes);
      }
    if (hi <= lo) {
      const cudaError_t e = cudaStreamSynchronize(s_);
      synced_ = e == cudaSuccess;
      return e;
    }
    unsigned char* stage = ::nrslam::backends::cuda::PinnedDownloadStage().Get(hi - lo);
    if (stage == nullptr) {
      out_stage_.resize(hi - lo);
      stage = out_stage_.data();
    }
    cudaError_t e = cudaMemcpyAsync(stage, static_cast<char*>(dev_) + lo, hi - lo, cudaMemcpyDeviceToHost, s_);
    if (e == cudaSuccess) e = cudaStreamSynchronize(s_);
    if (e != cudaSuccess) return e;
    synced_ = true;
    for (const Piece& o : outs_)
      if (o.bytes > 0) std::memcpy(o.host, stage + (o.off - lo), o.bytes);
    return cudaSuccess;
  }

 private:
  struct Piece {
    std::size_t off;
    void* host;
    std::size_t bytes;
  };
  std::size_t Reserve(std::size_t bytes) {
    const std::size_t off = (bytes_ + 15) & ~static_cast<std::size_t>(15);
    bytes_ = off + bytes;
    return off;
  }
  cudaStream_t s_;
  void* dev_ = nullptr;
  bool synced_ = false;
  std::size_t bytes_ = 0;
  std::vector<Piece> ins_, outs_;
  std::vector<unsigned char> in_stage_, out_stage_;
};

// The EM stage's results in a Staged block, reserved as contiguous outputs: both ping-pong buffers
// of p, dq and mu (buffer 0 also uploads a.p / a.dq / a.mu when `upload_initial`), e2, the stats
// and the parity; CopyBack picks the buffer the last iteration wrote.
class EmResults {
 public:
  EmResults(Staged& sb, const EmArgs& a, bool upload_initial) : n_(static_cast<std::size_t>(a.n)) {
    for (int k = 0; k < 2; ++k) {
      p_[k].resize(n_);
      mu_[k].resize(n_);
      dq_[k].resize(n_);
    }
    if (upload_initial) {
      o_p0_ = sb.InOut(a.p, p_[0].data(), n_);
      o_dq0_ = sb.InOut(a.dq, dq_[0].data(), n_);
      o_mu0_ = sb.InOut(a.mu, mu_[0].data(), n_);
    } else {
      o_p0_ = sb.Out(p_[0].data(), n_);
      o_dq0_ = sb.Out(dq_[0].data(), n_);
      o_mu0_ = sb.Out(mu_[0].data(), n_);
    }
    o_p1_ = sb.Out(p_[1].data(), n_);
    o_dq1_ = sb.Out(dq_[1].data(), n_);
    o_mu1_ = sb.Out(mu_[1].data(), n_);
    o_e2_ = sb.Out(a.e2, n_);
    o_st_ = sb.Out(&stats_, 1);
    o_par_ = sb.Out(&parity_, 1);
  }
  // The kernels' view (after sb.Allocate()); the initial sigma^2 and gamma are a's.
  EmDevice Device(const Staged& sb, const EmArgs& a, const V3* x1, const V3* x2, const std::int32_t* ids,
                  const double* w, const R1pState* r1p) const {
    return EmDevice{a.n, a.m2, a.dims, x1, x2, ids, w, sb.Ptr<double>(o_p0_), sb.Ptr<double>(o_p1_),
                    sb.Ptr<double>(o_e2_), sb.Ptr<Dq>(o_dq0_), sb.Ptr<Dq>(o_dq1_), sb.Ptr<double>(o_mu0_),
                    sb.Ptr<double>(o_mu1_), a.H2, a.outlier_density, a.sigma2, a.gamma, a.gamma_min, a.gamma_max,
                    a.p_floor, a.stop_tolerance, a.max_iterations, a.authors_normaliser, a.align_signs,
                    sb.Ptr<EmStats>(o_st_), sb.Ptr<int>(o_par_), r1p};
  }
  // Buffer 0 of p, dq and mu: the EM's input (the fused path's replay writes it).
  double* P0(const Staged& sb) const { return sb.Ptr<double>(o_p0_); }
  Dq* Dq0(const Staged& sb) const { return sb.Ptr<Dq>(o_dq0_); }
  double* Mu0(const Staged& sb) const { return sb.Ptr<double>(o_mu0_); }
  // After sb.Download(): dq / mu from the buffer of the last iteration's parity; p from it too
  // when a cooperative kernel ran (the single-block loop keeps p in buffer 0).
  void CopyBack(bool coop, const EmArgs& a, EmStats* stats) const {
    const int q = parity_ ? 1 : 0;
    const int pp = coop ? q : 0;
    std::copy(p_[pp].begin(), p_[pp].end(), a.p);
    std::copy(dq_[q].begin(), dq_[q].end(), a.dq);
    std::copy(mu_[q].begin(), mu_[q].end(), a.mu);
    *stats = stats_;
  }

 private:
  std::size_t n_;
  std::vector<double> p_[2], mu_[2];
  std::vector<Dq> dq_[2];
  EmStats stats_{};
  int parity_ = 0;
  std::size_t o_p0_, o_dq0_, o_mu0_, o_p1_, o_dq1_, o_mu1_, o_e2_, o_st_, o_par_;
};

}  // namespace

Status RunEm(const Context& ctx, const EmArgs& a, EmStats* stats) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t n = static_cast<std::size_t>(a.n), nm = n * static_cast<std::size_t>(a.m2);
  const bool device_graph = a.nb_ids == nullptr;
  if (device_graph && (a.m_nb < 1 || a.m_nb > a.n || 2 * a.m_nb != a.m2))
    return InternalError("emdq cuda::RunEm: bad neighbour count m_nb = " + std::to_string(a.m_nb));
  // One block: the inputs first (one upload), then the results (one download), then scratch.
  Staged sb(s);
  const std::size_t o_x1 = sb.In(a.x1, n), o_x2 = sb.In(a.x2, n);
  std::size_t o_ids = 0, o_w = 0, o_mask = 0;
  if (!device_graph) {
    o_ids = sb.In(a.nb_ids, nm);
    o_w = sb.In(a.nb_w, nm);
  } else if (a.weight_by_mask) {
    o_mask = sb.In(a.r1p_mask, n);
  }
  const EmResults results(sb, a, true);
  if (device_graph) {
    o_ids = sb.Tmp<std::int32_t>(nm);
    o_w = sb.Tmp<double>(nm);
  }
  const std::size_t o_terms = sb.Tmp<double>(8 * n);
  NRSLAM_CUDA_RETURN_IF_ERROR(sb.Allocate());
  V3* x1 = sb.Ptr<V3>(o_x1);
  V3* x2 = sb.Ptr<V3>(o_x2);
  std::int32_t* ids = sb.Ptr<std::int32_t>(o_ids);
  double* w = sb.Ptr<double>(o_w);
  if (device_graph) {
    const std::uint8_t* mask = a.weight_by_mask ? sb.Ptr<std::uint8_t>(o_mask) : nullptr;
    const KnnDevice kd{a.n, a.m_nb, a.m2, x1, x2, a.beta, a.leave_one_out, a.weight_by_mask, mask, ids, w, nullptr};
    const unsigned blocks = static_cast<unsigned>((2 * n + kKnnWarps - 1) / kKnnWarps);
    KnnGraphKernel<<<blocks, 32 * kKnnWarps, 0, s>>>(kd);
    NRSLAM_CUDA_CHECK_LAUNCH();
  }
  // The cooperative grid when it can be co-resident; else the single-block loop.
  bool coop = false;
  NRSLAM_RETURN_IF_ERROR(LaunchEm(s, results.Device(sb, a, x1, x2, ids, w, nullptr), sb.Ptr<double>(o_terms), &coop));
  NRSLAM_CUDA_RETURN_IF_ERROR(sb.Download());
  results.CopyBack(coop, a, stats);
  return Status::Ok();
}

Status ScoreR1pTrials(const Context& ctx, const R1pArgs& a) {
  if (a.num_trials == 0) return Status::Ok();
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t n = static_cast<std::size_t>(a.n), t = static_cast<std::size_t>(a.num_trials);
  Staged st(s);
  const std::size_t o_x1 = st.In(a.x1, n), o_x2 = st.In(a.x2, n), o_anchors = st.In(a.anchors, t);
  const std::size_t o_R = st.Out(a.out_R, t * 9), o_mu = st.Out(a.out_mu, t), o_count = st.Out(a.out_count, t);
  const std::size_t o_local = a.out_local ? st.Out(a.out_local, t) : st.Tmp<int>(t);
  const std::size_t o_score = st.Out(a.out_score, t), o_dist = st.Out(a.out_dist, t * n);
  NRSLAM_CUDA_RETURN_IF_ERROR(st.Allocate());
  const R1pDevice d{a.n, a.dims, a.irls_iterations, st.Ptr<V3>(o_x1), st.Ptr<V3>(o_x2), st.Ptr<std::int32_t>(o_anchors),
                    a.H, a.kappa, a.support_radius2, st.Ptr<double>(o_R), st.Ptr<double>(o_mu), st.Ptr<int>(o_local),
                    st.Ptr<int>(o_count), st.Ptr<double>(o_score), st.Ptr<double>(o_dist)};
  R1pTrialsKernel<<<static_cast<unsigned>(t), kR1pThreads, 0, s>>>(d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_CUDA_RETURN_IF_ERROR(st.Download());
  return Status::Ok();
}

Status EvaluateField(const Context& ctx, const FieldArgs& a) {
  if (a.num_queries == 0) return Status::Ok();
  if (a.k_field < 1 || a.k_field > kMaxFieldK || a.k_unc < 1 || a.k_unc > kMaxFieldK)
    return InvalidArgument("Emdq::EvaluateField (CUDA): field and uncertainty neighbours must be in [1, " +
                           std::to_string(kMaxFieldK) + "]");
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t nq = a.num_queries, n = static_cast<std::size_t>(a.n), ni = static_cast<std::size_t>(a.num_inliers);
  Staged st(s);
  const std::size_t o_q = st.In(a.queries, nq), o_x2i = st.In(a.x2_inliers, ni), o_inl = st.In(a.inlier_ids, ni);
  const std::size_t o_x2 = st.In(a.x2, n), o_dq = st.In(a.dq, n), o_mu = st.In(a.mu, n), o_e2 = st.In(a.e2, n);
  const std::size_t o_ox = st.Out(a.out_x, nq), o_odq = st.Out(a.out_dq, nq), o_omu = st.Out(a.out_mu, nq);
  const std::size_t o_ounc = st.Out(a.out_unc, nq);
  using Clock = std::chrono::steady_clock;
  const auto t0 = Clock::now();
  cudaEvent_t ev[2] = {};
  if (a.profile)
    for (auto& e : ev) cudaEventCreate(&e);
  NRSLAM_CUDA_RETURN_IF_ERROR(st.Allocate());
  const auto t1 = Clock::now();
  if (a.profile) cudaEventRecord(ev[0], s);
  const FieldDevice d{nq, st.Ptr<V3>(o_q), a.num_inliers, st.Ptr<V3>(o_x2i), st.Ptr<std::int32_t>(o_inl), a.n,
                      st.Ptr<V3>(o_x2), st.Ptr<Dq>(o_dq), st.Ptr<double>(o_mu), st.Ptr<double>(o_e2), a.dims,
                      a.k_field, a.k_unc, a.beta2, a.unc_mult, a.unc_len2, a.align_signs, st.Ptr<V3>(o_ox),
                      st.Ptr<Dq>(o_odq), st.Ptr<double>(o_omu), st.Ptr<double>(o_ounc)};
  FieldKernel<<<static_cast<unsigned>((nq + kFieldWarps - 1) / kFieldWarps), 32 * kFieldWarps, 0, s>>>(d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  if (a.profile) cudaEventRecord(ev[1], s);
  const auto t2 = Clock::now();
  NRSLAM_CUDA_RETURN_IF_ERROR(st.Download());
  if (a.profile) {
    const auto t3 = Clock::now();
    float kernel_ms = 0;
    cudaEventElapsedTime(&kernel_ms, ev[0], ev[1]);
    for (auto& e : ev) cudaEventDestroy(e);
    auto ms = [](Clock::time_point x, Clock::time_point y) { return std::chrono::duration<double, std::milli>(y - x).count(); };
    std::fprintf(stderr,
                 "emdq field cuda (%zu queries, k %d / %d): stage + upload %.3f, launch %.3f, kernel %.3f, download + sync "
                 "%.3f ms\n",
                 nq, a.k_field, a.k_unc, ms(t0, t1), ms(t1, t2), kernel_ms, ms(t2, t3));
  }
  return Status::Ok();
}

// The R1P mask factor of the graph weights (weight_by_mask), applied after the replay: the graph is
// built without it on a second stream while R1P scores and replays. w *= mask_j + 0.1 is the
// KnnGraphKernel's own last step, so the weights are the same bit for bit (0 stays 0).
__global__ void MaskWeightsKernel(std::size_t nm, const std::int32_t* ids, const std::uint8_t* mask, double* w,
                                  const R1pState* r1p) {
  if (r1p->s.failed) return;
  const std::size_t i = blockIdx.x * static_cast<std::size_t>(blockDim.x) + threadIdx.x;
  if (i >= nm) return;
  const int j = ids[i];
  if (j >= 0) w[i] *= mask[j] + 0.1;
}

// A second stream (and its fork / join events) per host thread and device, for work that does
// not depend on the main stream's recent kernels. ok is false when it could not be created (the
// caller then runs everything on the main stream).
struct AuxStream {
  cudaStream_t stream = nullptr;
  cudaEvent_t fork = nullptr, join = nullptr;
  int device = -1;
  bool ok = false;
  void Release() {
    if (stream) cudaStreamDestroy(stream);
    if (fork) cudaEventDestroy(fork);
    if (join) cudaEventDestroy(join);
    stream = nullptr;
    fork = join = nullptr;
    ok = false;
  }
  ~AuxStream() { Release(); }
};
AuxStream& AuxFor(int device) {
  thread_local AuxStream a;
  if (a.device != device) {
    a.Release();
    a.device = device;
    a.ok = cudaStreamCreateWithFlags(&a.stream, cudaStreamNonBlocking) == cudaSuccess &&
           cudaEventCreateWithFlags(&a.fork, cudaEventDisableTiming) == cudaSuccess &&
           cudaEventCreateWithFlags(&a.join, cudaEventDisableTiming) == cudaSuccess;
    if (!a.ok) {
      cudaGetLastError();
      a.Release();
    }
  }
  return a;
}

bool R1pEmFusedWanted() {  // read per call, as EmKernelWanted
  const char* v = std::getenv("NRSLAM_EMDQ_CUDA_FUSED");
  return !(v && std::string(v) == "0");
}

Status RunR1pEm(const Context& ctx, const R1pEmArgs& a, R1pSummary* r1p, EmStats* stats) {
  const EmArgs& em = a.em;
  if (em.n <= 0 || a.num_trials <= 0 || a.num_trials > em.n)
    return InternalError("emdq cuda::RunR1pEm: bad sizes n = " + std::to_string(em.n) + ", trials = " +
                         std::to_string(a.num_trials));
  if (em.m_nb < 1 || em.m_nb > em.n || 2 * em.m_nb != em.m2)
    return InternalError("emdq cuda::RunR1pEm: bad neighbour count m_nb = " + std::to_string(em.m_nb));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t n = static_cast<std::size_t>(em.n), T = static_cast<std::size_t>(a.num_trials);
  const std::size_t nm = n * static_cast<std::size_t>(em.m2);
  R1pState host_state{};
  Staged sb(s);
  const std::size_t o_x1 = sb.In(em.x1, n), o_x2 = sb.In(em.x2, n), o_anc = sb.In(a.anchors, T);
  // Outputs, one contiguous download.
  const std::size_t o_state = sb.Out(&host_state, 1), o_mask = sb.Out(a.mask, n);
  const EmResults results(sb, em, false);
  // Device-only.
  const std::size_t o_R = sb.Tmp<double>(9 * T), o_mut = sb.Tmp<double>(T), o_count = sb.Tmp<int>(T);
  const std::size_t o_score = sb.Tmp<double>(T), o_local = sb.Tmp<int>(T), o_dist = sb.Tmp<double>(T * n);
  const std::size_t o_best = sb.Tmp<double>(n), o_cons = sb.Tmp<double>(n);
  const std::size_t o_ids = sb.Tmp<std::int32_t>(nm), o_w = sb.Tmp<double>(nm), o_terms = sb.Tmp<double>(8 * n);

  cudaEvent_t ev[6] = {};
  if (a.profile)
    for (auto& e : ev) cudaEventCreate(&e);
  auto mark = [&](int i) {
    if (a.profile) cudaEventRecord(ev[i], s);
  };
  mark(0);
  NRSLAM_CUDA_RETURN_IF_ERROR(sb.Allocate());
  mark(1);
  V3* x1 = sb.Ptr<V3>(o_x1);
  V3* x2 = sb.Ptr<V3>(o_x2);
  std::int32_t* ids = sb.Ptr<std::int32_t>(o_ids);
  double* w = sb.Ptr<double>(o_w);
  const unsigned graph_blocks = static_cast<unsigned>((2 * n + kKnnWarps - 1) / kKnnWarps);
  // The neighbour graph does not depend on R1P (only its weights' mask factor does): built on a
  // second stream, joined after the replay. Until the join, any early return waits for it (the
  // block is freed on the main stream).
  AuxStream& aux = AuxFor(ctx.cuda_device());
  bool forked = false;
  struct JoinGuard {
    AuxStream& aux;
    bool& forked;
    ~JoinGuard() {
      if (forked) cudaStreamSynchronize(aux.stream);
    }
  } join_guard{aux, forked};
  if (aux.ok) {
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaEventRecord(aux.fork, s));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamWaitEvent(aux.stream, aux.fork, 0));
    forked = true;
    const KnnDevice kd{em.n, em.m_nb, em.m2, x1, x2, em.beta, em.leave_one_out, false, nullptr, ids, w, nullptr};
    KnnGraphKernel<<<graph_blocks, 32 * kKnnWarps, 0, aux.stream>>>(kd);
    NRSLAM_CUDA_CHECK_LAUNCH();
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaEventRecord(aux.join, aux.stream));
  }
  const R1pDevice rd{em.n, em.dims, a.irls_iterations, x1, x2, sb.Ptr<std::int32_t>(o_anc), a.H, a.kappa,
                     a.support_radius2, sb.Ptr<double>(o_R), sb.Ptr<double>(o_mut), sb.Ptr<int>(o_local),
                     sb.Ptr<int>(o_count), sb.Ptr<double>(o_score), sb.Ptr<double>(o_dist)};
  R1pTrialsKernel<<<static_cast<unsigned>(T), kR1pThreads, 0, s>>>(rd);
  NRSLAM_CUDA_CHECK_LAUNCH();
  mark(2);
  R1pState* state = sb.Ptr<R1pState>(o_state);
  std::uint8_t* mask = sb.Ptr<std::uint8_t>(o_mask);
  const ReplayDevice rp{em.n, a.num_trials, em.dims, x1, x2, sb.Ptr<std::int32_t>(o_anc), sb.Ptr<double>(o_R),
                        sb.Ptr<double>(o_mut), sb.Ptr<int>(o_count), sb.Ptr<double>(o_score), sb.Ptr<int>(o_local),
                        sb.Ptr<double>(o_dist), a.H, a.support_radius2 > 0, a.min_inliers, a.min_local_inliers,
                        a.check_scale, a.min_scale, a.max_scale, a.log_fail, a.min_r1p_ratio, em.H2,
                        em.outlier_density, em.gamma_min, em.gamma_max, em.p_floor, em.authors_normaliser, mask,
                        sb.Ptr<double>(o_best), sb.Ptr<double>(o_cons), results.Dq0(sb), results.Mu0(sb),
                        results.P0(sb), state};
  R1pReplayKernel<<<1, kReplayThreads, 0, s>>>(rp);
  NRSLAM_CUDA_CHECK_LAUNCH();
  mark(3);
  if (forked) {
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamWaitEvent(s, aux.join, 0));
    forked = false;  // joined: the main stream's later work (and the free) follows the graph
    if (em.weight_by_mask) {
      MaskWeightsKernel<<<static_cast<unsigned>((nm + 255) / 256), 256, 0, s>>>(nm, ids, mask, w, state);
      NRSLAM_CUDA_CHECK_LAUNCH();
    }
  } else {
    const KnnDevice kd{em.n, em.m_nb, em.m2, x1, x2, em.beta, em.leave_one_out, em.weight_by_mask, mask, ids, w, state};
    KnnGraphKernel<<<graph_blocks, 32 * kKnnWarps, 0, s>>>(kd);
    NRSLAM_CUDA_CHECK_LAUNCH();
  }
  mark(4);
  bool coop = false;
  // sigma^2 starts at em.sigma2 (H^2); gamma is the replay's (R1pState), read on the device.
  NRSLAM_RETURN_IF_ERROR(LaunchEm(s, results.Device(sb, em, x1, x2, ids, w, state), sb.Ptr<double>(o_terms), &coop));
  mark(5);
  NRSLAM_CUDA_RETURN_IF_ERROR(sb.Download());
  if (a.profile) {
    float t[5] = {0, 0, 0, 0, 0};
    for (int i = 0; i < 5; ++i) cudaEventElapsedTime(&t[i], ev[i], ev[i + 1]);
    std::fprintf(stderr,
                 "emdq cuda fused (n=%d, %d trials): upload %.3f, r1p score %.3f, replay %.3f, graph (join) %.3f, em %.3f ms "
                 "(%s)\n",
                 em.n, a.num_trials, t[0], t[1], t[2], t[3], t[4],
                 coop ? (EmKernelWanted() == EmKernel::kWarp ? "warp grid" : "thread grid") : "single block");
    for (auto& e : ev) cudaEventDestroy(e);
  }
  *r1p = host_state.s;
  if (host_state.s.failed) return Status::Ok();  // the caller reports the failure; no EM ran
  // The replay wrote p/dq/mu into buffer 0; the EM ping-pongs as in RunEm.
  results.CopyBack(coop, em, stats);
  return Status::Ok();
}

}  // namespace nrslam::backends::emdq::cuda
