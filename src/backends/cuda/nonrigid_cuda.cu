// CUDA backend of the volumetric non-rigid tracker: the shared element functions as kernels on the
// context's stream; scatters by atomicAdd, reductions per block then one double atomic per value.
#include <cuda_runtime.h>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"
#include "backends/nonrigid_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cuda {
namespace {

constexpr int kBlock = 256;

unsigned Blocks(std::int64_t n) {
  const std::int64_t b = (n + kBlock - 1) / kBlock;
  return static_cast<unsigned>(b < 1 ? 1 : b);
}
cudaStream_t StreamOf(const Context& ctx) { return static_cast<cudaStream_t>(ctx.impl().stream); }

struct AtomicAddF {
  __host__ __device__ void operator()(float* a, float v) const {
#ifdef __CUDA_ARCH__
    atomicAdd(a, v);
#else
    *a += v;
#endif
  }
};

// Block-wide sum of a double, added to *out by thread 0.
__device__ void BlockAddDouble(double v, double* out) {
  __shared__ double sh[kBlock];
  sh[threadIdx.x] = v;
  __syncthreads();
  for (int s = kBlock / 2; s > 0; s >>= 1) {
    if (threadIdx.x < s) sh[threadIdx.x] += sh[threadIdx.x + s];
    __syncthreads();
  }
  if (threadIdx.x == 0) atomicAdd(out, sh[0]);
}

// Small device scratch for counters / sums, copied back and freed.
template <typename T>
struct Scratch {
  T* d = nullptr;
  cudaStream_t s;
  std::size_t n;
  Scratch(cudaStream_t stream, std::size_t count) : s(stream), n(count) {}
  cudaError_t Init(const T* init) {
    cudaError_t e = PoolMallocAsync(reinterpret_cast<void**>(&d), n * sizeof(T), s);
    if (e != cudaSuccess) return e;
    return cudaMemcpyAsync(d, init, n * sizeof(T), cudaMemcpyHostToDevice, s);
  }
  cudaError_t Fetch(T* host) {
    cudaError_t e = cudaMemcpyAsync(host, d, n * sizeof(T), cudaMemcpyDeviceToHost, s);
    if (e == cudaSuccess) e = cudaStreamSynchronize(s);
    return e;
  }
  ~Scratch() {
    if (d) cudaFreeAsync(d, s);
  }
};

// ---- field ----
__global__ void FieldApplyKernel(kernels::GridView g, const Float3* points, const Float3* normals, std::int64_t n,
                                 Float3* out, Float3* out_normals, unsigned long long* c) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const Float3 p = points[i];
  if (!kernels::Finite3(p)) {
    atomicMin(&c[2], static_cast<unsigned long long>(i));
    out[i] = p;
    if (out_normals) out_normals[i] = normals[i];
    return;
  }
  const int code = kernels::FieldApply(g, p, normals ? normals + i : nullptr, out + i, out_normals ? out_normals + i : nullptr);
  if (code == 1) atomicAdd(&c[0], 1ull);
  if (code == 2) atomicAdd(&c[1], 1ull);
}

// ---- ICP ----
__global__ void IcpKernel(kernels::IcpArgs a, std::int64_t m, double* sums) {
  float s[kernels::kIcpSums];
  for (int k = 0; k < kernels::kIcpSums; ++k) s[k] = 0.f;
  for (std::int64_t k = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x; k < m;
       k += static_cast<std::int64_t>(gridDim.x) * blockDim.x) {
    float J[6], r;
    if (kernels::IcpTerm(a, k * a.stride, J, &r)) kernels::IcpAccumulate(J, r, s);
  }
  __shared__ float sh[kBlock / 32][kernels::kIcpSums];
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  for (int k = 0; k < kernels::kIcpSums; ++k) {
    float v = s[k];
    for (int off = 16; off > 0; off >>= 1) v += __shfl_down_sync(0xffffffffu, v, off);
    if (lane == 0) sh[warp][k] = v;
  }
  __syncthreads();
  if (threadIdx.x < kernels::kIcpSums) {
    double t = 0;
    for (int w = 0; w < kBlock / 32; ++w) t += sh[w][threadIdx.x];
    atomicAdd(&sums[threadIdx.x], t);
  }
}

__global__ void DownsampleKernel(const float* src, int sw, int sh, float* dst, int dw, int dh, float mn, float mx, float j) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= static_cast<std::int64_t>(dw) * dh) return;
  dst[i] = kernels::DownsamplePixel(src, sw, sh, static_cast<int>(i % dw), static_cast<int>(i / dw), mn, mx, j);
}

__global__ void AssociateKernel(kernels::AssocArgs a, unsigned long long* c) {
  __shared__ unsigned int local[5];
  if (threadIdx.x < 5) local[threadIdx.x] = 0;
  __syncthreads();
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < a.num_points) atomicAdd(&local[kernels::AssociateSample(a, i)], 1u);
  __syncthreads();
  if (threadIdx.x < 5 && local[threadIdx.x]) atomicAdd(&c[threadIdx.x], static_cast<unsigned long long>(local[threadIdx.x]));
}

__global__ void BuildTermsKernel(kernels::GridView g, const Float3* points, const DenseMatch* matches, std::int64_t n,
                                 float wp2, float wpp2, kernels::DataTerm* terms, unsigned long long* c) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  kernels::DataTerm d;
  bool incomplete = false;
  if (kernels::MakeDenseTerm(g, points[i], matches[i], wp2, wpp2, &d, &incomplete)) {
    const unsigned long long slot = atomicAdd(&c[0], 1ull);
    terms[slot] = d;
  }
  if (incomplete) atomicAdd(&c[1], 1ull);
}

// ---- energy ----
__global__ void TermCostKernel(kernels::EnergyView v, std::int64_t b, std::int64_t e, double* out) {
  const std::int64_t i = b + blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  BlockAddDouble(i < e ? static_cast<double>(kernels::TermCost(v, v.terms[i])) : 0.0, out);
}
__global__ void EdgeCostKernel(kernels::EnergyView v, double* out) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  BlockAddDouble(i < v.num_edges ? static_cast<double>(kernels::EdgeCost(v, v.edges[i])) : 0.0, out);
}
__global__ void ConCostKernel(kernels::EnergyView v, double* out) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  BlockAddDouble(i < v.num_nodes ? static_cast<double>(kernels::ConCost(v, static_cast<int>(i))) : 0.0, out);
}
__global__ void TermGradKernel(kernels::EnergyView v, float* g, float* d) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_terms) return;
  AtomicAddF add;
  kernels::TermGradDiag(v, v.terms[i], g, d, add);
}
__global__ void EdgeGradKernel(kernels::EnergyView v, float* g, float* d) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_edges) return;
  AtomicAddF add;
  kernels::EdgeGradDiag(v, v.edges[i], g, d, add);
}
__global__ void ConGradKernel(kernels::EnergyView v, float* g, float* d) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_nodes) return;
  kernels::ConGradDiag(v, static_cast<int>(i), g, d);
}
__global__ void TermApplyKernel(kernels::EnergyView v, const float* p, float* q) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_terms) return;
  AtomicAddF add;
  kernels::TermApply(v, v.terms[i], p, q, add);
}
__global__ void EdgeApplyKernel(kernels::EnergyView v, const float* p, float* q) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_edges) return;
  AtomicAddF add;
  kernels::EdgeApply(v, v.edges[i], p, q, add);
}
__global__ void ConApplyKernel(kernels::EnergyView v, const float* p, float* q) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= v.num_nodes) return;
  kernels::ConApply(v, static_cast<int>(i), p, q);
}

// ---- hierarchy and vectors ----
__global__ void ProlongKernel(const kernels::ProlongEntry* e, std::int64_t nf, const float* coarse, float* fine) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= nf) return;
  float acc[6] = {0, 0, 0, 0, 0, 0};
  for (int c = 0; c < 8; ++c) {
    const std::int32_t j = e[i].coarse[c];
    if (j < 0) continue;
    for (int k = 0; k < 6; ++k) acc[k] += e[i].w[c] * coarse[6 * j + k];
  }
  for (int k = 0; k < 6; ++k) fine[6 * i + k] = acc[k];
}
__global__ void RestrictKernel(const kernels::ProlongEntry* e, std::int64_t nf, const float* fine, float* coarse, bool sq) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i >= nf) return;
  for (int c = 0; c < 8; ++c) {
    const std::int32_t j = e[i].coarse[c];
    if (j < 0) continue;
    const float w = sq ? e[i].w[c] * e[i].w[c] : e[i].w[c];
    for (int k = 0; k < 6; ++k) atomicAdd(&coarse[6 * j + k], w * fine[6 * i + k]);
  }
}
__global__ void DotKernel(const float* a, const float* b, std::int64_t n, double* out) {
  double s = 0;
  for (std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x; i < n;
       i += static_cast<std::int64_t>(gridDim.x) * blockDim.x)
    s += static_cast<double>(a[i]) * b[i];
  BlockAddDouble(s, out);
}
__global__ void AxpyKernel(std::int64_t n, float alpha, const float* x, float* y) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < n) y[i] += alpha * x[i];
}
__global__ void XpbyKernel(std::int64_t n, const float* z, float beta, float* p) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < n) p[i] = z[i] + beta * p[i];
}
__global__ void PrecondKernel(std::int64_t n, const float* r, const float* d, float lambda, float eps, float* z) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < n) z[i] = r[i] / ((1.f + lambda) * d[i] + eps);
}
__global__ void DampKernel(std::int64_t n, const float* p, const float* d, float lambda, float eps, float* q) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < n) q[i] += (lambda * d[i] + eps) * p[i];
}
__global__ void FillKernel(std::int64_t n, float v, float* x) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < n) x[i] = v;
}
__global__ void UpdateKernel(std::int64_t n, const Float3* pos, const Quat4* rot, const float* delta, Float3* op, Quat4* orot) {
  const std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x;
  if (i < n) kernels::NodeUpdate(pos[i], rot[i], delta + 6 * i, op + i, orot + i);
}

}  // namespace

Status FieldApply(const Context& ctx, const kernels::GridView& g, const Float3* points, const Float3* normals,
                  std::int64_t n, Float3* out, Float3* out_normals, std::int64_t counts[2], std::int64_t* first_bad) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Scratch<unsigned long long> c(s, 3);
  const unsigned long long init[3] = {0ull, 0ull, ~0ull};
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Init(init));
  FieldApplyKernel<<<Blocks(n), kBlock, 0, s>>>(g, points, normals, n, out, out_normals, c.d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  unsigned long long h[3];
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Fetch(h));
  counts[0] = static_cast<std::int64_t>(h[0]);
  counts[1] = static_cast<std::int64_t>(h[1]);
  *first_bad = h[2] == ~0ull ? -1 : static_cast<std::int64_t>(h[2]);
  return Status::Ok();
}

Status IcpReduce(const Context& ctx, const kernels::IcpArgs& a, double sums[kernels::kIcpSums]) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Scratch<double> c(s, kernels::kIcpSums);
  double init[kernels::kIcpSums] = {};
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Init(init));
  const std::int64_t m = (a.num_points + a.stride - 1) / a.stride;
  unsigned blocks = Blocks(m);
  if (blocks > 512) blocks = 512;
  IcpKernel<<<blocks, kBlock, 0, s>>>(a, m, c.d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Fetch(sums));
  return Status::Ok();
}

Status Downsample(const Context& ctx, const float* src, int sw, int sh, float* dst, int dw, int dh, float min_d,
                  float max_d, float max_jump) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  DownsampleKernel<<<Blocks(static_cast<std::int64_t>(dw) * dh), kBlock, 0, StreamOf(ctx)>>>(src, sw, sh, dst, dw, dh, min_d,
                                                                                             max_d, max_jump);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status Associate(const Context& ctx, const kernels::AssocArgs& a, std::int64_t counts[5]) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Scratch<unsigned long long> c(s, 5);
  const unsigned long long init[5] = {};
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Init(init));
  AssociateKernel<<<Blocks(a.num_points), kBlock, 0, s>>>(a, c.d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  unsigned long long h[5];
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Fetch(h));
  for (int i = 0; i < 5; ++i) counts[i] = static_cast<std::int64_t>(h[i]);
  return Status::Ok();
}

Status BuildDenseTerms(const Context& ctx, const kernels::GridView& g, const Float3* points, const DenseMatch* matches,
                       std::int64_t n, float w_plane2, float w_point2, kernels::DataTerm* terms, std::int64_t* count,
                       std::int64_t* incomplete) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Scratch<unsigned long long> c(s, 2);
  const unsigned long long init[2] = {};
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Init(init));
  BuildTermsKernel<<<Blocks(n), kBlock, 0, s>>>(g, points, matches, n, w_plane2, w_point2, terms, c.d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  unsigned long long h[2];
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Fetch(h));
  *count = static_cast<std::int64_t>(h[0]);
  *incomplete = static_cast<std::int64_t>(h[1]);
  return Status::Ok();
}

Status EnergyCost(const Context& ctx, const kernels::EnergyView& v, std::int64_t num_dense, double out[4]) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Scratch<double> c(s, 4);
  const double init[4] = {};
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Init(init));
  if (num_dense > 0) TermCostKernel<<<Blocks(num_dense), kBlock, 0, s>>>(v, 0, num_dense, c.d);
  if (v.num_terms > num_dense) TermCostKernel<<<Blocks(v.num_terms - num_dense), kBlock, 0, s>>>(v, num_dense, v.num_terms, c.d + 1);
  if (v.num_edges > 0) EdgeCostKernel<<<Blocks(v.num_edges), kBlock, 0, s>>>(v, c.d + 2);
  if (v.w_con > 0 && v.num_nodes > 0) ConCostKernel<<<Blocks(v.num_nodes), kBlock, 0, s>>>(v, c.d + 3);
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Fetch(out));
  return Status::Ok();
}

Status GradDiag(const Context& ctx, const kernels::EnergyView& v, float* g, float* diag) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  const std::size_t bytes = 6ull * v.num_nodes * sizeof(float);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(g, 0, bytes, s));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(diag, 0, bytes, s));
  if (v.num_terms > 0) TermGradKernel<<<Blocks(v.num_terms), kBlock, 0, s>>>(v, g, diag);
  if (v.num_edges > 0) EdgeGradKernel<<<Blocks(v.num_edges), kBlock, 0, s>>>(v, g, diag);
  if (v.w_con > 0) ConGradKernel<<<Blocks(v.num_nodes), kBlock, 0, s>>>(v, g, diag);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status ApplyJtJ(const Context& ctx, const kernels::EnergyView& v, const float* p, float* q) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(q, 0, 6ull * v.num_nodes * sizeof(float), s));
  if (v.num_terms > 0) TermApplyKernel<<<Blocks(v.num_terms), kBlock, 0, s>>>(v, p, q);
  if (v.num_edges > 0) EdgeApplyKernel<<<Blocks(v.num_edges), kBlock, 0, s>>>(v, p, q);
  if (v.w_con > 0) ConApplyKernel<<<Blocks(v.num_nodes), kBlock, 0, s>>>(v, p, q);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status Prolong(const Context& ctx, const kernels::ProlongEntry* e, std::int64_t num_fine, const float* coarse, float* fine) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  ProlongKernel<<<Blocks(num_fine), kBlock, 0, StreamOf(ctx)>>>(e, num_fine, coarse, fine);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status Restrict(const Context& ctx, const kernels::ProlongEntry* e, std::int64_t num_fine, const float* fine, float* coarse,
                std::int64_t num_coarse, bool squared) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(coarse, 0, 6ull * num_coarse * sizeof(float), s));
  RestrictKernel<<<Blocks(num_fine), kBlock, 0, s>>>(e, num_fine, fine, coarse, squared);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

Status Dot(const Context& ctx, const float* a, const float* b, std::int64_t n, double* out) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t s = StreamOf(ctx);
  Scratch<double> c(s, 1);
  const double init = 0;
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Init(&init));
  unsigned blocks = Blocks(n);
  if (blocks > 1024) blocks = 1024;
  DotKernel<<<blocks, kBlock, 0, s>>>(a, b, n, c.d);
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_CUDA_RETURN_IF_ERROR(c.Fetch(out));
  return Status::Ok();
}

#define NR_ELEMENTWISE(call)                                   \
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device())); \
  call;                                                        \
  NRSLAM_CUDA_CHECK_LAUNCH();                                  \
  return Status::Ok()

Status Axpy(const Context& ctx, std::int64_t n, float alpha, const float* x, float* y) {
  NR_ELEMENTWISE((AxpyKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(n, alpha, x, y)));
}
Status Xpby(const Context& ctx, std::int64_t n, const float* z, float beta, float* p) {
  NR_ELEMENTWISE((XpbyKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(n, z, beta, p)));
}
Status Precondition(const Context& ctx, std::int64_t n, const float* r, const float* diag, float lambda, float eps, float* z) {
  NR_ELEMENTWISE((PrecondKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(n, r, diag, lambda, eps, z)));
}
Status AddDamping(const Context& ctx, std::int64_t n, const float* p, const float* diag, float lambda, float eps, float* q) {
  NR_ELEMENTWISE((DampKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(n, p, diag, lambda, eps, q)));
}
Status Fill(const Context& ctx, std::int64_t n, float value, float* x) {
  NR_ELEMENTWISE((FillKernel<<<Blocks(n), kBlock, 0, StreamOf(ctx)>>>(n, value, x)));
}
Status UpdateNodes(const Context& ctx, std::int64_t num_nodes, const Float3* pos, const Quat4* rot, const float* delta,
                   Float3* out_pos, Quat4* out_rot) {
  NR_ELEMENTWISE((UpdateKernel<<<Blocks(num_nodes), kBlock, 0, StreamOf(ctx)>>>(num_nodes, pos, rot, delta, out_pos, out_rot)));
}

}  // namespace nrslam::backends::cuda
