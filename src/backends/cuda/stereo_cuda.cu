// CUDA backend of the stereo matcher. Kernels on the context's stream:
//   CensusKernel     census of both images and left flags, 32x8 tiles staged in shared memory;
//   PathKernel<K>    one warp per path line, K disparities per lane in registers, neighbours
//                    exchanged with warp shuffles, costs computed on the fly from the census
//                    strings (no cost volume), 16-bit aggregated costs;
//   RightWtaKernel   right-view disparities from the aggregated volume;
//   FinalizeKernel   winner-take-all, uniqueness, sub-pixel, left-right check and flags.
// The per-pixel decisions are the shared element functions of kernels/stereo_kernels.hpp.
#include <cuda_runtime.h>

#include <span>

#include "backends/cuda/cuda_check.cuh"
#include "backends/stereo_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cuda {
namespace {

using kernels::StereoParams;

constexpr int kTileW = 32;
constexpr int kTileH = 8;

__global__ void CensusKernel(const std::uint8_t* __restrict__ left, const std::uint8_t* __restrict__ right,
                             StereoParams p, std::uint64_t* __restrict__ cl, std::uint64_t* __restrict__ cr,
                             std::uint8_t* __restrict__ flags) {
  constexpr int SW = kTileW + 2 * kernels::kPadX;
  constexpr int SH = kTileH + 2 * kernels::kPadY;
  __shared__ std::uint8_t tl[SH][SW];
  __shared__ std::uint8_t tr[SH][SW];
  const int x0 = blockIdx.x * kTileW, y0 = blockIdx.y * kTileH;
  const int padded_h = p.height + 2 * kernels::kPadY;
  for (int i = threadIdx.y * kTileW + threadIdx.x; i < SW * SH; i += kTileW * kTileH) {
    const int sx = i % SW, sy = i / SW;
    const int gx = min(x0 + sx, p.pitch - 1), gy = min(y0 + sy, padded_h - 1);
    const std::size_t g = static_cast<std::size_t>(gy) * p.pitch + gx;
    tl[sy][sx] = left[g];
    tr[sy][sx] = right[g];
  }
  __syncthreads();
  const int x = x0 + threadIdx.x, y = y0 + threadIdx.y;
  if (x >= p.width || y >= p.height) return;
  const std::uint8_t* cl_ptr = &tl[threadIdx.y + kernels::kPadY][threadIdx.x + kernels::kPadX];
  const std::uint8_t* cr_ptr = &tr[threadIdx.y + kernels::kPadY][threadIdx.x + kernels::kPadX];
  const std::size_t i = static_cast<std::size_t>(y) * p.width + x;
  cl[i] = kernels::CensusAt(cl_ptr, SW);
  cr[i] = kernels::CensusAt(cr_ptr, SW);
  flags[i] = kernels::PixelFlags(cl_ptr, cr_ptr, SW, p.saturation, p.texture_min_sum);
}

__device__ __forceinline__ int WarpMin(int v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v = min(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}

// The loads of one path step: matching costs of the lane's K disparities, the aggregated costs
// so far (unless this is the first direction) and the left intensity. Issued one step ahead so
// that their latency overlaps the previous step's arithmetic.
template <int K>
__device__ __forceinline__ void LoadStep(const std::uint8_t* __restrict__ left_padded,
                                         const std::uint64_t* __restrict__ cl, const std::uint64_t* __restrict__ cr,
                                         const std::uint16_t* __restrict__ agg, const StereoParams& p, int first,
                                         int kbase, int x, int y, int* c, int* s, int* intensity) {
  const std::size_t row = static_cast<std::size_t>(y) * p.width;
  const std::uint64_t l = __ldg(cl + row + x);
  *intensity = __ldg(left_padded + static_cast<std::size_t>(y + kernels::kPadY) * p.pitch + x + kernels::kPadX);
  const std::uint16_t* sp = agg + (row + x) * p.dstride;
#pragma unroll
  for (int j = 0; j < K; ++j) {
    const int k = kbase + j;
    c[j] = 0;
    s[j] = 0;
    if (k < p.num_disp) {
      const int xr = x - p.min_disp - k;
      c[j] = (xr < 0 || xr >= p.width) ? kernels::kMaxCensusCost : __popcll(l ^ __ldg(cr + row + xr));
      if (!first) s[j] = sp[k];
    }
  }
}

template <int K>
__global__ void __launch_bounds__(128) PathKernel(const std::uint8_t* __restrict__ left_padded,
                                                  const std::uint64_t* __restrict__ cl,
                                                  const std::uint64_t* __restrict__ cr, StereoParams p, int dx,
                                                  int dy, int nlines, int first, std::uint16_t* __restrict__ agg) {
  const int lane = threadIdx.x & 31;
  const int line = blockIdx.x * (blockDim.x / 32) + threadIdx.x / 32;
  if (line >= nlines) return;  // whole warps leave together
  int x, y;
  kernels::PathStart(line, dx, dy, p.width, p.height, &x, &y);
  const int big = kernels::kPathBig;
  int prev[K];
#pragma unroll
  for (int j = 0; j < K; ++j) prev[j] = big;
  int prev_min = 0;
  int prev_intensity = 0;
  bool start = true;
  const int kbase = lane * K;
  int c_cur[K], s_cur[K], i_cur;
  LoadStep<K>(left_padded, cl, cr, agg, p, first, kbase, x, y, c_cur, s_cur, &i_cur);
  bool inside = true;  // the path start is inside the image by construction
  while (inside) {
    const int nx = x + dx, ny = y + dy;
    const bool next_inside = nx >= 0 && nx < p.width && ny >= 0 && ny < p.height;  // warp-uniform
    int c_nxt[K], s_nxt[K], i_nxt = 0;
    if (next_inside) LoadStep<K>(left_padded, cl, cr, agg, p, first, kbase, nx, ny, c_nxt, s_nxt, &i_nxt);
    const int p2 = kernels::EdgeP2(p.p1, p.p2, p.p2_gamma, i_cur, prev_intensity);
    const int left_nb = __shfl_up_sync(0xffffffffu, prev[K - 1], 1);
    const int right_nb = __shfl_down_sync(0xffffffffu, prev[0], 1);
    int cur[K];
    int vmin = big;
#pragma unroll
    for (int j = 0; j < K; ++j) {
      const int k = kbase + j;
      int lr;
      if (start) {
        lr = c_cur[j];
      } else {
        const int a = prev[j];
        const int b = j > 0 ? prev[j - 1] : (lane > 0 ? left_nb : big);
        const int d = j + 1 < K ? prev[j + 1] : (lane < 31 ? right_nb : big);
        const int t = min(min(a, min(b, d) + p.p1), prev_min + p2);
        lr = c_cur[j] + t - prev_min;
      }
      if (k >= p.num_disp) lr = big;
      cur[j] = lr;
      vmin = min(vmin, lr);
    }
    std::uint16_t* sp = agg + (static_cast<std::size_t>(y) * p.width + x) * p.dstride;
#pragma unroll
    for (int j = 0; j < K; ++j) {
      const int k = kbase + j;
      if (k < p.num_disp) sp[k] = static_cast<std::uint16_t>(first ? cur[j] : s_cur[j] + cur[j]);
      prev[j] = cur[j];
    }
    prev_min = WarpMin(vmin);
    prev_intensity = i_cur;
    start = false;
#pragma unroll
    for (int j = 0; j < K; ++j) {
      c_cur[j] = c_nxt[j];
      s_cur[j] = s_nxt[j];
    }
    i_cur = i_nxt;
    x = nx;
    y = ny;
    inside = next_inside;
  }
}

__global__ void RightWtaKernel(const std::uint16_t* __restrict__ agg, StereoParams p, std::int16_t* __restrict__ rd) {
  const int x = blockIdx.x * blockDim.x + threadIdx.x, y = blockIdx.y;
  if (x >= p.width) return;
  const std::uint16_t* srow = agg + static_cast<std::size_t>(y) * p.width * p.dstride;
  rd[static_cast<std::size_t>(y) * p.width + x] = static_cast<std::int16_t>(kernels::WtaRight(srow, x, p));
}

__global__ void FinalizeKernel(const std::uint16_t* __restrict__ agg, const std::uint8_t* __restrict__ flags,
                               const std::int16_t* __restrict__ rd, StereoParams p, float* __restrict__ disp,
                               float* __restrict__ conf, std::uint8_t* __restrict__ valid) {
  const int x = blockIdx.x * blockDim.x + threadIdx.x, y = blockIdx.y;
  if (x >= p.width) return;
  const std::size_t row = static_cast<std::size_t>(y) * p.width;
  const std::size_t i = row + x;
  const kernels::WtaResult w = kernels::WtaLeft(agg + i * p.dstride, p);
  const bool ok = kernels::FinalizePixel(w, x, flags + row, rd + row, p);
  disp[i] = ok ? w.disparity : __int_as_float(0x7fc00000);
  conf[i] = ok ? w.confidence : 0.0f;
  valid[i] = ok ? 255 : 0;
}

template <int K>
void LaunchPath(const StereoParams& p, cudaStream_t st, const std::uint8_t* left, const std::uint64_t* cl,
                const std::uint64_t* cr, int dx, int dy, int first, std::uint16_t* agg) {
  const int nlines = kernels::PathStartCount(dx, dy, p.width, p.height);
  constexpr int kWarps = 4;
  PathKernel<K><<<(nlines + kWarps - 1) / kWarps, kWarps * 32, 0, st>>>(left, cl, cr, p, dx, dy, nlines, first, agg);
}

}  // namespace

Status ComputeStereo(const Context& ctx, const StereoParams& p, int num_paths, const StereoFrame& f,
                     StereoWorkspace* ws) {
  cudaStream_t st = static_cast<cudaStream_t>(ctx.impl().stream);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  const std::size_t npix = static_cast<std::size_t>(p.width) * p.height;
  const std::size_t npad = static_cast<std::size_t>(p.pitch) * (p.height + 2 * kernels::kPadY);
  NRSLAM_RETURN_IF_ERROR(ws->left.Upload(std::span<const std::uint8_t>(f.left_padded, npad)));
  NRSLAM_RETURN_IF_ERROR(ws->right.Upload(std::span<const std::uint8_t>(f.right_padded, npad)));
  NRSLAM_RETURN_IF_ERROR(ws->census_left.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->census_right.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->flags.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->aggregated.Resize(npix * p.dstride));
  NRSLAM_RETURN_IF_ERROR(ws->right_disp.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->disparity.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->confidence.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->valid.Resize(npix));

  const dim3 tile(kTileW, kTileH);
  const dim3 tiles((p.width + kTileW - 1) / kTileW, (p.height + kTileH - 1) / kTileH);
  CensusKernel<<<tiles, tile, 0, st>>>(ws->left.data(), ws->right.data(), p, ws->census_left.data(),
                                       ws->census_right.data(), ws->flags.data());
  NRSLAM_CUDA_CHECK_LAUNCH();

  const int per_lane = (p.num_disp + 31) / 32;
  for (int dir = 0; dir < num_paths; ++dir) {
    int dx, dy;
    kernels::PathDirection(dir, &dx, &dy);
    const int first = dir == 0 ? 1 : 0;
    auto* agg = ws->aggregated.data();
    const auto* left = ws->left.data();
    const auto* cl = ws->census_left.data();
    const auto* cr = ws->census_right.data();
    if (per_lane <= 1)
      LaunchPath<1>(p, st, left, cl, cr, dx, dy, first, agg);
    else if (per_lane <= 2)
      LaunchPath<2>(p, st, left, cl, cr, dx, dy, first, agg);
    else if (per_lane <= 4)
      LaunchPath<4>(p, st, left, cl, cr, dx, dy, first, agg);
    else if (per_lane <= 8)
      LaunchPath<8>(p, st, left, cl, cr, dx, dy, first, agg);
    else if (per_lane <= 16)
      LaunchPath<16>(p, st, left, cl, cr, dx, dy, first, agg);
    else
      LaunchPath<32>(p, st, left, cl, cr, dx, dy, first, agg);
    NRSLAM_CUDA_CHECK_LAUNCH();
  }

  const dim3 rows((p.width + 127) / 128, p.height);
  RightWtaKernel<<<rows, 128, 0, st>>>(ws->aggregated.data(), p, ws->right_disp.data());
  NRSLAM_CUDA_CHECK_LAUNCH();
  FinalizeKernel<<<rows, 128, 0, st>>>(ws->aggregated.data(), ws->flags.data(), ws->right_disp.data(), p,
                                       ws->disparity.data(), ws->confidence.data(), ws->valid.data());
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_RETURN_IF_ERROR(ws->disparity.Download(std::span<float>(f.out_disparity, npix)));
  NRSLAM_RETURN_IF_ERROR(ws->confidence.Download(std::span<float>(f.out_confidence, npix)));
  NRSLAM_RETURN_IF_ERROR(ws->valid.Download(std::span<std::uint8_t>(f.out_valid, npix)));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(st));
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
