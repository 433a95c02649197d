// CUDA backend of the stereo matcher. Kernels on the context's stream:
//   CensusKernel   census of both images and the left flags, 32x8 tiles staged in shared memory
//                  (border replicated by clamping, as the CPU's padded images);
//   PathKernel     every aggregation direction in one launch: one warp per path line, K
//                  disparities per lane in registers, neighbours exchanged with warp shuffles,
//                  costs computed on the fly from the census strings. Each direction writes its
//                  own volume (8-bit when P2 + the largest census cost fits, else 16-bit), so
//                  no path waits for another and no path reads a volume back;
//   WtaKernel      one block per row: the per-path costs summed, left winner-take-all (a warp per
//                  pixel), the right view's winners by shared-memory atomicMin of (cost, index),
//                  then uniqueness, sub-pixel, left-right check and flags;
//   Speckle*       the speckle filter as union-find over the linked 4-neighbours, first inside
//                  32x8 tiles in shared memory, then across the tile borders; sizes by
//                  warp-aggregated atomics (the regions are the connected components, the same
//                  as the host flood fill's).
// The per-pixel decisions are the shared element functions of kernels/stereo_kernels.hpp and
// the sums are integers, so the result is the CPU backend's.
#include <cuda_runtime.h>

#include <cstdio>
#include <cstdlib>
#include <span>

#include "backends/cuda/cuda_check.cuh"
#include "backends/stereo_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cuda {
namespace {

using kernels::StereoParams;

constexpr int kTileW = 32;
constexpr int kTileH = 8;
constexpr int kMaxDirs = 8;
constexpr int kWtaWarps = 8;
constexpr unsigned kNoRight = 0xFFFFFFFFu;

__global__ void CensusKernel(const std::uint8_t* __restrict__ left, const std::uint8_t* __restrict__ right,
                             StereoParams p, std::uint64_t* __restrict__ cl, std::uint64_t* __restrict__ cr,
                             std::uint8_t* __restrict__ flags) {
  constexpr int SW = kTileW + 2 * kernels::kPadX;
  constexpr int SH = kTileH + 2 * kernels::kPadY;
  __shared__ std::uint8_t tl[SH][SW];
  __shared__ std::uint8_t tr[SH][SW];
  const int x0 = blockIdx.x * kTileW, y0 = blockIdx.y * kTileH;
  for (int i = threadIdx.y * kTileW + threadIdx.x; i < SW * SH; i += kTileW * kTileH) {
    const int sx = i % SW, sy = i / SW;
    const int gx = min(max(x0 + sx - kernels::kPadX, 0), p.width - 1);
    const int gy = min(max(y0 + sy - kernels::kPadY, 0), p.height - 1);
    const std::size_t g = static_cast<std::size_t>(gy) * p.width + gx;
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
__device__ __forceinline__ unsigned WarpMinU(unsigned v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v = min(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}

// The directions of one PathKernel launch: direction i owns lines [line_begin[i],
// line_begin[i + 1]) and writes volume out[i].
template <typename T>
struct PathSet {
  int count = 0;
  int dx[kMaxDirs] = {}, dy[kMaxDirs] = {};
  int line_begin[kMaxDirs + 1] = {};
  T* out[kMaxDirs] = {};
};

// Matching costs of the lane's K disparities and the grey value at (x, y). Issued one step
// ahead so that their latency overlaps the previous step's arithmetic.
template <int K>
__device__ __forceinline__ void LoadStep(const std::uint8_t* __restrict__ grey, const std::uint64_t* __restrict__ cl,
                                         const std::uint64_t* __restrict__ cr, const StereoParams& p, int kbase, int x,
                                         int y, int* c, int* intensity) {
  const std::size_t row = static_cast<std::size_t>(y) * p.width;
  const std::uint64_t l = __ldg(cl + row + x);
  *intensity = __ldg(grey + row + x);
#pragma unroll
  for (int j = 0; j < K; ++j) {
    const int xr = x - p.min_disp - kbase - j;
    c[j] = (xr < 0 || xr >= p.width) ? kernels::kMaxCensusCost : __popcll(l ^ __ldg(cr + row + xr));
  }
}

// Stores the lane's K costs at dst (the pixel's volume entry + kbase); `n` of them are inside
// the pixel's stride. Whole chunks as 8-byte (or narrower) stores: the volume stride is a
// multiple of 8 entries, so each chunk is aligned to its size.
template <typename T, int K>
__device__ __forceinline__ void StoreCosts(T* __restrict__ dst, const int* v, int n) {
  constexpr int kBytes = K * static_cast<int>(sizeof(T));
  if (n >= K) {
    if constexpr (kBytes >= 8) {
      constexpr int kPer = 8 / static_cast<int>(sizeof(T));
#pragma unroll
      for (int w = 0; w < K / kPer; ++w) {
        unsigned long long word = 0;
#pragma unroll
        for (int j = 0; j < kPer; ++j)
          word |= static_cast<unsigned long long>(static_cast<T>(v[w * kPer + j])) << (8 * sizeof(T) * j);
        reinterpret_cast<unsigned long long*>(dst)[w] = word;
      }
    } else if constexpr (kBytes == 4) {
      unsigned word = 0;
#pragma unroll
      for (int j = 0; j < K; ++j) word |= static_cast<unsigned>(static_cast<T>(v[j])) << (8 * sizeof(T) * j);
      *reinterpret_cast<unsigned*>(dst) = word;
    } else {
#pragma unroll
      for (int j = 0; j < K; ++j) dst[j] = static_cast<T>(v[j]);
    }
  } else {
#pragma unroll
    for (int j = 0; j < K; ++j)
      if (j < n) dst[j] = static_cast<T>(v[j]);
  }
}

template <typename T, int K>
__global__ void __launch_bounds__(128) PathKernel(const std::uint8_t* __restrict__ grey,
                                                  const std::uint64_t* __restrict__ cl,
                                                  const std::uint64_t* __restrict__ cr, StereoParams p,
                                                  PathSet<T> set) {
  const int lane = threadIdx.x & 31;
  const int gline = blockIdx.x * (blockDim.x / 32) + threadIdx.x / 32;
  if (gline >= set.line_begin[set.count]) return;  // whole warps leave together
  int dir = 0;
  while (gline >= set.line_begin[dir + 1]) ++dir;
  const int dx = set.dx[dir], dy = set.dy[dir];
  T* __restrict__ out = set.out[dir];
  int x, y;
  kernels::PathStart(gline - set.line_begin[dir], dx, dy, p.width, p.height, &x, &y);
  const int big = kernels::kPathBig;
  const int kbase = lane * K;
  const int in_stride = min(K, max(p.dstride - kbase, 0));  // entries of this lane inside the stride
  int prev[K];
#pragma unroll
  for (int j = 0; j < K; ++j) prev[j] = big;
  int prev_min = 0;
  int prev_intensity = 0;
  bool start = true;
  int c_cur[K], i_cur;
  LoadStep<K>(grey, cl, cr, p, kbase, x, y, c_cur, &i_cur);
  bool inside = true;  // the path start is inside the image by construction
  while (inside) {
    const int nx = x + dx, ny = y + dy;
    const bool next_inside = nx >= 0 && nx < p.width && ny >= 0 && ny < p.height;  // warp-uniform
    int c_nxt[K], i_nxt = 0;
    if (next_inside) LoadStep<K>(grey, cl, cr, p, kbase, nx, ny, c_nxt, &i_nxt);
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
    if (in_stride > 0)
      StoreCosts<T, K>(out + (static_cast<std::size_t>(y) * p.width + x) * p.dstride + kbase, cur, in_stride);
#pragma unroll
    for (int j = 0; j < K; ++j) {
      prev[j] = cur[j];
      c_cur[j] = c_nxt[j];
    }
    prev_min = WarpMin(vmin);
    prev_intensity = i_cur;
    start = false;
    i_cur = i_nxt;
    x = nx;
    y = ny;
    inside = next_inside;
  }
}

// Four consecutive entries of a volume (the index is a multiple of 4 inside the stride).
__device__ __forceinline__ void Load4(const std::uint8_t* __restrict__ v, int* out) {
  const unsigned w = __ldg(reinterpret_cast<const unsigned*>(v));
  out[0] = w & 0xFF;
  out[1] = (w >> 8) & 0xFF;
  out[2] = (w >> 16) & 0xFF;
  out[3] = w >> 24;
}
__device__ __forceinline__ void Load4(const std::uint16_t* __restrict__ v, int* out) {
  const uint2 w = __ldg(reinterpret_cast<const uint2*>(v));
  out[0] = w.x & 0xFFFF;
  out[1] = w.x >> 16;
  out[2] = w.y & 0xFFFF;
  out[3] = w.y >> 16;
}

struct SharedRight {
  const unsigned* best;  // (cost << 16 | k) of the right pixel's winner, kNoRight = none
  __device__ int operator()(int xr) const {
    const unsigned b = best[xr];
    return b == kNoRight ? -1 : static_cast<int>(b & 0xFFFFu);
  }
};

// One block of kWtaWarps warps per row. Dynamic shared memory: the right winners of the row
// (width words), then one row of summed costs per warp (dstride half-words each).
template <typename T>
__global__ void __launch_bounds__(kWtaWarps * 32)
    WtaKernel(const T* __restrict__ vols, int nvols, std::size_t vol_elems, const std::uint8_t* __restrict__ flags,
              StereoParams p, float* __restrict__ disp, float* __restrict__ conf, std::uint8_t* __restrict__ valid) {
  extern __shared__ unsigned smem[];
  unsigned* right_best = smem;
  const int warp = threadIdx.x / 32, lane = threadIdx.x & 31;
  std::uint16_t* sums = reinterpret_cast<std::uint16_t*>(smem + p.width) + warp * p.dstride;
  const int y = blockIdx.x;
  const std::size_t row = static_cast<std::size_t>(y) * p.width;
  for (int x = threadIdx.x; x < p.width; x += blockDim.x) right_best[x] = kNoRight;
  __syncthreads();

  for (int x = warp; x < p.width; x += kWtaWarps) {
    const std::size_t base = (row + x) * p.dstride;
    unsigned lane_best = 0xFFFFFFFFu;
    for (int kb = lane * 4; kb < p.num_disp; kb += 128) {
      int s[4] = {0, 0, 0, 0};
      for (int v = 0; v < nvols; ++v) {
        int c[4];
        Load4(vols + v * vol_elems + base + kb, c);
#pragma unroll
        for (int j = 0; j < 4; ++j) s[j] += c[j];
      }
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int k = kb + j;
        if (k >= p.num_disp) break;
        sums[k] = static_cast<std::uint16_t>(s[j]);
        const unsigned packed = (static_cast<unsigned>(s[j]) << 16) | static_cast<unsigned>(k);
        lane_best = min(lane_best, packed);
        const int xr = x - p.min_disp - k;
        if (xr >= 0 && xr < p.width) atomicMin(&right_best[xr], packed);
      }
    }
    const unsigned best_packed = WarpMinU(lane_best);
    const int best = static_cast<int>(best_packed & 0xFFFFu);
    const int c1 = static_cast<int>(best_packed >> 16);
    __syncwarp();
    int lane_c2 = 0x7FFFFFFF;
    for (int k = lane; k < p.num_disp; k += 32) {
      const int dk = k - best;
      if (dk >= -1 && dk <= 1) continue;
      lane_c2 = min(lane_c2, static_cast<int>(sums[k]));
    }
    const int c2 = WarpMin(lane_c2);
    if (lane == 0) {
      const bool inner = best > 0 && best + 1 < p.num_disp;
      const kernels::WtaResult w =
          kernels::WtaFromValues(best, c1, c2, inner ? sums[best - 1] : 0, inner ? sums[best + 1] : 0, p);
      disp[row + x] = w.disparity;
      conf[row + x] = w.confidence;
      valid[row + x] = w.unique ? 1 : 0;
    }
    __syncwarp();  // the warp's sums row is written again for the next pixel
  }
  __syncthreads();  // the row's right winners and left decisions are complete

  for (int x = threadIdx.x; x < p.width; x += blockDim.x) {
    const std::size_t i = row + x;
    kernels::WtaResult w;
    w.disparity = disp[i];
    w.confidence = conf[i];
    w.unique = valid[i] != 0;
    w.best = 0;  // not read by FinalizePixelWith
    const bool ok = kernels::FinalizePixelWith(w, x, flags + row, SharedRight{right_best}, p);
    disp[i] = ok ? w.disparity : __int_as_float(0x7fc00000);
    conf[i] = ok ? w.confidence : 0.0f;
    valid[i] = ok ? 255 : 0;
  }
}

// Speckle filter: union-find with atomicMin on the roots (labels only ever decrease and always
// point at an ancestor, so a label is <= its index, every find terminates, and the path
// halving writes of concurrent finds are harmless).
__device__ __forceinline__ int FindRoot(volatile int* label, int i) {
  int l = label[i];
  while (l != i) {
    const int g = label[l];
    if (g != l) label[i] = g;  // path halving
    i = l;
    l = g;
  }
  return i;
}

// Shared-memory union-find of one tile (local indices; the smallest local index is the root).
__device__ __forceinline__ int FindLocal(volatile int* s, int t) {
  while (s[t] != t) t = s[t];
  return t;
}

// Unites the sets of a and b: the larger root is pointed at the smaller one by atomicMin, retried
// while another thread changed it first. Find: FindRoot (global labels) or FindLocal (a tile).
template <int (*Find)(volatile int*, int)>
__device__ void UniteWith(int* label, int a, int b) {
  for (;;) {
    a = Find(label, a);
    b = Find(label, b);
    if (a == b) return;
    if (a < b) {
      const int old = atomicMin(&label[b], a);
      if (old == b) return;
      b = old;
    } else {
      const int old = atomicMin(&label[a], b);
      if (old == a) return;
      a = old;
    }
  }
}

constexpr int kSpTileW = 32, kSpTileH = 8;

// Pass 1: the unions inside each 32x8 tile in shared memory; every pixel's global label becomes
// its tile root's global index (row-major order within a tile is the global order, so labels
// stay <= indices). Sizes are cleared.
__global__ void __launch_bounds__(kSpTileW* kSpTileH)
    SpeckleTileKernel(const float* __restrict__ disp, const std::uint8_t* __restrict__ valid, int w, int h,
                      float range, int* __restrict__ label, int* __restrict__ size) {
  __shared__ int s[kSpTileW * kSpTileH];
  const int tx = threadIdx.x, ty = threadIdx.y, t = ty * kSpTileW + tx;
  const int x = blockIdx.x * kSpTileW + tx, y = blockIdx.y * kSpTileH + ty;
  const bool inside = x < w && y < h;
  const int i = y * w + x;
  s[t] = t;
  __syncthreads();
  bool v = false;
  float d = 0;
  if (inside) {
    v = valid[i] != 0;
    d = disp[i];
    if (v && tx + 1 < kSpTileW && x + 1 < w && valid[i + 1] && kernels::SpeckleLinked(d, disp[i + 1], range))
      UniteWith<FindLocal>(s, t, t + 1);
    if (v && ty + 1 < kSpTileH && y + 1 < h && valid[i + w] && kernels::SpeckleLinked(d, disp[i + w], range))
      UniteWith<FindLocal>(s, t, t + kSpTileW);
  }
  __syncthreads();
  if (!inside) return;
  const int r = FindLocal(s, t);
  label[i] = (blockIdx.y * kSpTileH + r / kSpTileW) * w + blockIdx.x * kSpTileW + r % kSpTileW;
  size[i] = 0;
}

// Pass 2: the unions across tile borders (right column and bottom row of each tile).
__global__ void SpeckleBorderKernel(const float* __restrict__ disp, const std::uint8_t* __restrict__ valid, int w,
                                    int h, float range, int* label) {
  const int x = blockIdx.x * blockDim.x + threadIdx.x, y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x >= w || y >= h) return;
  const bool right_edge = (x % kSpTileW) == kSpTileW - 1, bottom_edge = (y % kSpTileH) == kSpTileH - 1;
  if (!right_edge && !bottom_edge) return;
  const int i = y * w + x;
  if (!valid[i]) return;
  const float d = disp[i];
  if (right_edge && x + 1 < w && valid[i + 1] && kernels::SpeckleLinked(d, disp[i + 1], range))
    UniteWith<FindRoot>(label, i, i + 1);
  if (bottom_edge && y + 1 < h && valid[i + w] && kernels::SpeckleLinked(d, disp[i + w], range))
    UniteWith<FindRoot>(label, i, i + w);
}

// Pass 3: each valid pixel's root, and the region sizes with one atomicAdd per (warp, root).
__global__ void SpeckleCountKernel(const std::uint8_t* __restrict__ valid, int n, int* label, int* size) {
  const int i = blockIdx.x * blockDim.x + threadIdx.x;
  const bool v = i < n && valid[i];
  int r = -1;
  if (v) {
    r = FindRoot(label, i);
    label[i] = r;
  }
  const unsigned group = __match_any_sync(0xffffffffu, r);
  const int leader = __ffs(group) - 1;
  if (v && (threadIdx.x & 31) == leader) atomicAdd(&size[r], __popc(group));
}

__global__ void SpeckleApplyKernel(int n, int window, const int* __restrict__ label, const int* __restrict__ size,
                                   float* __restrict__ disp, float* __restrict__ conf,
                                   std::uint8_t* __restrict__ valid) {
  const int i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= n || !valid[i]) return;
  if (size[label[i]] < window) {
    disp[i] = __int_as_float(0x7fc00000);
    conf[i] = 0.0f;
    valid[i] = 0;
  }
}

template <typename T, int K>
void LaunchPaths(const StereoParams& p, cudaStream_t st, const std::uint8_t* grey, const std::uint64_t* cl,
                 const std::uint64_t* cr, const PathSet<T>& set) {
  constexpr int kWarps = 4;
  const int nlines = set.line_begin[set.count];
  PathKernel<T, K><<<(nlines + kWarps - 1) / kWarps, kWarps * 32, 0, st>>>(grey, cl, cr, p, set);
}

template <typename T>
Status RunPaths(const StereoParams& p, int num_paths, cudaStream_t st, StereoWorkspace* ws, std::size_t npix) {
  const std::size_t vol_elems = npix * p.dstride;
  NRSLAM_RETURN_IF_ERROR(ws->path_costs.Resize(vol_elems * num_paths * sizeof(T)));
  T* vols = reinterpret_cast<T*>(ws->path_costs.data());
  PathSet<T> set;
  set.count = num_paths;
  for (int dir = 0; dir < num_paths; ++dir) {
    kernels::PathDirection(dir, &set.dx[dir], &set.dy[dir]);
    set.line_begin[dir + 1] = set.line_begin[dir] + kernels::PathStartCount(set.dx[dir], set.dy[dir], p.width, p.height);
    set.out[dir] = vols + dir * vol_elems;
  }
  const auto* grey = ws->left.data();
  const auto* cl = ws->census_left.data();
  const auto* cr = ws->census_right.data();
  const int per_lane = (p.num_disp + 31) / 32;
  if (per_lane <= 1)
    LaunchPaths<T, 1>(p, st, grey, cl, cr, set);
  else if (per_lane <= 2)
    LaunchPaths<T, 2>(p, st, grey, cl, cr, set);
  else if (per_lane <= 4)
    LaunchPaths<T, 4>(p, st, grey, cl, cr, set);
  else if (per_lane <= 8)
    LaunchPaths<T, 8>(p, st, grey, cl, cr, set);
  else if (per_lane <= 16)
    LaunchPaths<T, 16>(p, st, grey, cl, cr, set);
  else
    LaunchPaths<T, 32>(p, st, grey, cl, cr, set);
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

template <typename T>
Status RunWta(const StereoParams& p, int num_paths, cudaStream_t st, StereoWorkspace* ws, std::size_t npix) {
  const std::size_t vol_elems = npix * p.dstride;
  const T* vols = reinterpret_cast<const T*>(ws->path_costs.data());
  const std::size_t shared = static_cast<std::size_t>(p.width) * sizeof(unsigned) +
                             static_cast<std::size_t>(kWtaWarps) * p.dstride * sizeof(std::uint16_t);
  if (shared > 48 * 1024) {
    int device = 0, limit = 0;
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaGetDevice(&device));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaDeviceGetAttribute(&limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device));
    if (shared > static_cast<std::size_t>(limit))
      return InvalidArgument("CUDA stereo: an image " + std::to_string(p.width) + " pixels wide with " +
                             std::to_string(p.num_disp) + " disparities needs " + std::to_string(shared) +
                             " bytes of shared memory per row, the device allows " + std::to_string(limit));
    NRSLAM_CUDA_RETURN_IF_ERROR(
        cudaFuncSetAttribute(WtaKernel<T>, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(shared)));
  }
  WtaKernel<T><<<p.height, kWtaWarps * 32, shared, st>>>(vols, num_paths, vol_elems, ws->flags.data(), p,
                                                         ws->disparity.data(), ws->confidence.data(),
                                                         ws->valid.data());
  NRSLAM_CUDA_CHECK_LAUNCH();
  return Status::Ok();
}

// NRSLAM_STEREO_PROFILE=1: per-stage device times of every call on stderr.
bool ProfileStages() {
  static const bool on = [] {
    const char* v = std::getenv("NRSLAM_STEREO_PROFILE");
    return v && *v && *v != '0';
  }();
  return on;
}

}  // namespace

Status ComputeStereo(const Context& ctx, const StereoParams& p, int num_paths, const SpeckleParams& speckle,
                     const StereoFrame& f, StereoWorkspace* ws) {
  cudaStream_t st = static_cast<cudaStream_t>(ctx.impl().stream);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  if (num_paths < 1 || num_paths > kMaxDirs) return InvalidArgument("CUDA stereo: num_paths must be 1..8");
  const std::size_t npix = static_cast<std::size_t>(p.width) * p.height;
  NRSLAM_RETURN_IF_ERROR(ws->left.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->right.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->census_left.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->census_right.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->flags.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->disparity.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->confidence.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(ws->valid.Resize(npix));
  if (speckle.window > 0) {
    NRSLAM_RETURN_IF_ERROR(ws->labels.Resize(npix));
    NRSLAM_RETURN_IF_ERROR(ws->region_size.Resize(npix));
  }

  const bool profile = ProfileStages();
  cudaEvent_t ev[6] = {};
  constexpr int kStages = 5;
  if (profile)
    for (auto& e : ev) NRSLAM_CUDA_RETURN_IF_ERROR(cudaEventCreate(&e));
  auto mark = [&](int i) {
    if (profile) cudaEventRecord(ev[i], st);
  };

  mark(0);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(ws->left.data(), f.left_grey, npix, cudaMemcpyHostToDevice, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(ws->right.data(), f.right_grey, npix, cudaMemcpyHostToDevice, st));
  const dim3 tile(kTileW, kTileH);
  const dim3 tiles((p.width + kTileW - 1) / kTileW, (p.height + kTileH - 1) / kTileH);
  CensusKernel<<<tiles, tile, 0, st>>>(ws->left.data(), ws->right.data(), p, ws->census_left.data(),
                                       ws->census_right.data(), ws->flags.data());
  NRSLAM_CUDA_CHECK_LAUNCH();
  mark(1);

  // 8-bit path volumes when every path cost fits: Lr <= C + P2 <= kMaxCensusCost + p2.
  const bool narrow = p.p2 + kernels::kMaxCensusCost <= 255;
  NRSLAM_RETURN_IF_ERROR(narrow ? RunPaths<std::uint8_t>(p, num_paths, st, ws, npix)
                                : RunPaths<std::uint16_t>(p, num_paths, st, ws, npix));
  mark(2);
  NRSLAM_RETURN_IF_ERROR(narrow ? RunWta<std::uint8_t>(p, num_paths, st, ws, npix)
                                : RunWta<std::uint16_t>(p, num_paths, st, ws, npix));
  mark(3);

  const int n = static_cast<int>(npix);
  const int threads = 256, blocks = (n + threads - 1) / threads;
  if (speckle.window > 0) {
    const dim3 tb(kSpTileW, kSpTileH), tg((p.width + kSpTileW - 1) / kSpTileW, (p.height + kSpTileH - 1) / kSpTileH);
    SpeckleTileKernel<<<tg, tb, 0, st>>>(ws->disparity.data(), ws->valid.data(), p.width, p.height, speckle.range,
                                         ws->labels.data(), ws->region_size.data());
    NRSLAM_CUDA_CHECK_LAUNCH();
    const dim3 b2(32, 8), g2((p.width + 31) / 32, (p.height + 7) / 8);
    SpeckleBorderKernel<<<g2, b2, 0, st>>>(ws->disparity.data(), ws->valid.data(), p.width, p.height, speckle.range,
                                           ws->labels.data());
    NRSLAM_CUDA_CHECK_LAUNCH();
    SpeckleCountKernel<<<blocks, threads, 0, st>>>(ws->valid.data(), n, ws->labels.data(), ws->region_size.data());
    NRSLAM_CUDA_CHECK_LAUNCH();
    SpeckleApplyKernel<<<blocks, threads, 0, st>>>(n, speckle.window, ws->labels.data(), ws->region_size.data(),
                                                   ws->disparity.data(), ws->confidence.data(), ws->valid.data());
    NRSLAM_CUDA_CHECK_LAUNCH();
  }
  mark(4);
  NRSLAM_CUDA_RETURN_IF_ERROR(
      cudaMemcpyAsync(f.out_disparity, ws->disparity.data(), npix * sizeof(float), cudaMemcpyDeviceToHost, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(
      cudaMemcpyAsync(f.out_confidence, ws->confidence.data(), npix * sizeof(float), cudaMemcpyDeviceToHost, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(f.out_valid, ws->valid.data(), npix, cudaMemcpyDeviceToHost, st));
  mark(5);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(st));
  if (profile) {
    float ms[kStages] = {};
    for (int i = 0; i < kStages; ++i) cudaEventElapsedTime(&ms[i], ev[i], ev[i + 1]);
    std::fprintf(stderr,
                 "nrslam stereo (cuda, %dx%d, %d disparities, %d paths, %d-bit paths): upload+census %.3f ms, "
                 "paths %.3f ms, wta %.3f ms, speckle %.3f ms, download %.3f ms\n",
                 p.width, p.height, p.num_disp, num_paths, narrow ? 8 : 16, ms[0], ms[1], ms[2], ms[3], ms[4]);
    for (auto& e : ev) cudaEventDestroy(e);
  }
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
