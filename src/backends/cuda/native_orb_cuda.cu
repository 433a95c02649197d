// CUDA backend of the native ORB front end, all on the context's stream:
//   PyramidKernel       one launch per level > 0 (bilinear from the previous level);
//   SmoothFastKernel    all levels in one launch: 32x8 tiles with a 4-pixel halo in shared memory,
//                       separable 9-tap binomial smoothing and the FAST-9 score;
//   CandidateKernel     all levels: 3x3 NMS, Harris response, sort keys appended with an atomic;
//   cub radix sort of the keys (fixed capacity; unused slots are all-ones and sort last);
//   FlagKernel + cub select: the first per_cell keys of each (level, cell) segment;
//   DescribeKernel      one warp per keypoint: moments, angle bin, 256 tests as 8 ballots;
//   one copy of count, keypoints and descriptors to pinned host memory, one synchronisation.
// The descriptors stay on the device (DeviceDescriptors) for MatchKernel: one thread per query,
// train descriptors staged through shared memory, both directions in one launch.
// Element functions are those of kernels/orb_kernels.hpp, as on the CPU.
#include <cuda_runtime.h>

#include <algorithm>
#include <cstring>
#include <mutex>
#include <vector>
#include <cub/device/device_radix_sort.cuh>
#include <cub/device/device_select.cuh>

#include "backends/cuda/cuda_check.cuh"
#include "backends/native_orb_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::orb::cuda {
namespace {

namespace ko = kernels::orb;
namespace cubw = CUB_NS_QUALIFIER;  // cub inside the CUB_WRAPPED_NAMESPACE

constexpr int kTileW = 32, kTileH = 8, kHalo = 4;
constexpr int kMatchThreads = 64;
constexpr int kDescribeWarps = 4;

cudaStream_t StreamOf(const Context& ctx) { return static_cast<cudaStream_t>(ctx.impl().stream); }

// Device array that only grows (contents are not kept).
template <typename T>
class DevArray {
 public:
  DevArray() = default;
  DevArray(const DevArray&) = delete;
  DevArray& operator=(const DevArray&) = delete;
  ~DevArray() {
    if (p_ != nullptr) cudaFree(p_);
  }
  T* data() { return p_; }
  const T* data() const { return p_; }
  bool empty() const { return n_ == 0; }
  Status Reserve(std::size_t n) {
    if (n <= n_) return Status::Ok();
    if (p_ != nullptr) cudaFree(p_);
    p_ = nullptr;
    n_ = 0;
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaMalloc(reinterpret_cast<void**>(&p_), std::max<std::size_t>(n, 1) * sizeof(T)));
    n_ = n;
    return Status::Ok();
  }

 private:
  T* p_ = nullptr;
  std::size_t n_ = 0;
};

template <typename T>
Status Grow(const Context&, DevArray<T>* b, std::size_t n) {
  return b->Reserve(n);
}

struct PinnedDeleter {
  void operator()(void* p) const {
    if (p != nullptr) cudaFreeHost(p);
  }
};

// Device buffers for the per-image descriptors. A result keeps its buffer (for matching with a
// later image); when the last reference goes, the buffer returns here instead of to cudaFree, which
// would synchronise the device on every frame. The pool lives as long as any buffer it lent.
struct DescriptorPool {
  std::mutex mutex;
  std::size_t bytes = 0;                 // size of every buffer; a larger request empties the pool
  std::vector<std::uint32_t*> free_list;
  ~DescriptorPool() {
    for (std::uint32_t* p : free_list) cudaFree(p);
  }
  static Expected<std::shared_ptr<std::uint32_t>> Acquire(const std::shared_ptr<DescriptorPool>& pool,
                                                          std::size_t bytes) {
    std::uint32_t* p = nullptr;
    {
      std::lock_guard<std::mutex> lock(pool->mutex);
      if (bytes > pool->bytes) {
        for (std::uint32_t* q : pool->free_list) cudaFree(q);
        pool->free_list.clear();
        pool->bytes = bytes;
      }
      bytes = pool->bytes;
      if (!pool->free_list.empty()) {
        p = pool->free_list.back();
        pool->free_list.pop_back();
      }
    }
    if (p == nullptr) NRSLAM_CUDA_RETURN_IF_ERROR(cudaMalloc(reinterpret_cast<void**>(&p), bytes));
    return std::shared_ptr<std::uint32_t>(p, [pool, bytes](std::uint32_t* q) {
      std::lock_guard<std::mutex> lock(pool->mutex);
      if (bytes == pool->bytes) pool->free_list.push_back(q);
      else cudaFree(q);
    });
  }
};

struct CudaWorkspace : Workspace {
  std::shared_ptr<DescriptorPool> descriptor_pool = std::make_shared<DescriptorPool>();
  DevArray<std::uint8_t> pyr, smooth, flags, cub_temp;
  DevArray<std::uint16_t> score;
  DevArray<std::uint64_t> keys, sorted, selected;
  DevArray<int> counters;  // [0] candidates, [1] selected, [2] output count
  DevArray<Test> tests;
  DevArray<Keypoint> keypoints;
  DevArray<BestMatch> best;
  std::unique_ptr<void, PinnedDeleter> host;  // pinned staging
  std::size_t host_bytes = 0;
  std::size_t capacity = 0;
  std::size_t cub_bytes = 0;

  Status HostBytes(std::size_t n) {
    if (n <= host_bytes) return Status::Ok();
    void* p = nullptr;
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaMallocHost(&p, n));
    host.reset(p);
    host_bytes = n;
    return Status::Ok();
  }
};

__global__ void PyramidKernel(const std::uint8_t* __restrict__ src, int sw, int sh, std::uint8_t* __restrict__ dst,
                              int dw, int dh, int inv_x16, int inv_y16) {
  const int x = blockIdx.x * blockDim.x + threadIdx.x, y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x >= dw || y >= dh) return;
  dst[y * dw + x] = ko::PyramidPixel(src, sw, sh, inv_x16, inv_y16, x, y);
}

__global__ void __launch_bounds__(kTileW* kTileH)
    SmoothFastKernel(ko::Pyramid P, const std::uint8_t* __restrict__ pyr, std::uint8_t* __restrict__ smooth,
                     std::uint16_t* __restrict__ score, int t) {
  constexpr int SW = kTileW + 2 * kHalo, SH = kTileH + 2 * kHalo;
  __shared__ std::uint8_t tile[SH][SW];
  __shared__ int hs[SH][kTileW];
  const ko::Level L = P.level[blockIdx.z];
  const int x0 = blockIdx.x * kTileW, y0 = blockIdx.y * kTileH;
  if (x0 >= L.width || y0 >= L.height) return;
  const int w = L.width, h = L.height;
  const std::uint8_t* img = pyr + L.offset;
  const int tid = threadIdx.y * kTileW + threadIdx.x;
  for (int i = tid; i < SW * SH; i += kTileW * kTileH) {
    const int sx = i % SW, sy = i / SW;
    const int gx = ko::ClampInt(x0 - kHalo + sx, 0, w - 1), gy = ko::ClampInt(y0 - kHalo + sy, 0, h - 1);
    tile[sy][sx] = img[gy * w + gx];
  }
  __syncthreads();
  for (int i = tid; i < SH * kTileW; i += kTileW * kTileH) {
    const int r = i / kTileW, c = i % kTileW;
    const int gx = x0 + c;
    int s = 0;
    // Columns outside the level repeat the border pixel, as SmoothRow's clamp does.
#pragma unroll
    for (int k = -ko::kSmoothRadius; k <= ko::kSmoothRadius; ++k) {
      const int sx = ko::ClampInt(gx + k, 0, w - 1) - (x0 - kHalo);
      s += ko::BinomialWeight(k) * tile[r][sx];
    }
    hs[r][c] = s;
  }
  __syncthreads();
  const int x = x0 + threadIdx.x, y = y0 + threadIdx.y;
  if (x >= w || y >= h) return;
  int s = 0;
#pragma unroll
  for (int k = -ko::kSmoothRadius; k <= ko::kSmoothRadius; ++k) {
    const int r = ko::ClampInt(y + k, 0, h - 1) - (y0 - kHalo);
    s += ko::BinomialWeight(k) * hs[r][threadIdx.x];
  }
  smooth[L.offset + y * w + x] = ko::SmoothFinish(s);
  const bool inside = x >= ko::kEdge && x < w - ko::kEdge && y >= ko::kEdge && y < h - ko::kEdge;
  score[L.offset + y * w + x] =
      static_cast<std::uint16_t>(inside ? ko::FastScore(&tile[0][0], SW, threadIdx.x + kHalo, threadIdx.y + kHalo, t) : 0);
}

__global__ void CandidateKernel(ko::Pyramid P, const std::uint8_t* __restrict__ pyr,
                                const std::uint16_t* __restrict__ score, std::uint64_t* __restrict__ keys,
                                int* __restrict__ count, int capacity) {
  const ko::Level L = P.level[blockIdx.z];
  const int x = blockIdx.x * blockDim.x + threadIdx.x, y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x < ko::kEdge || y < ko::kEdge || x >= L.width - ko::kEdge || y >= L.height - ko::kEdge) return;
  if (!ko::NmsKeep(score + L.offset, L.width, x, y)) return;
  const long long r = ko::HarrisResponse(pyr + L.offset, L.width, x, y);
  if (r <= 0) return;
  const int slot = atomicAdd(count, 1);
  if (slot < capacity) keys[slot] = ko::CandidateKey(L.segment0 + ko::CellOf(L, x, y), r, y * L.width + x);
}

__global__ void FlagKernel(ko::Pyramid P, const std::uint64_t* __restrict__ sorted, const int* __restrict__ count,
                           int capacity, std::uint8_t* __restrict__ flags) {
  const int i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= capacity) return;
  const int n = min(*count, capacity);
  if (i >= n) {
    flags[i] = 0;
    return;
  }
  const int seg = ko::KeySegment(sorted[i]);
  // First index of the segment: lower bound of seg << shift in sorted[0..i].
  const std::uint64_t target = static_cast<std::uint64_t>(seg) << ko::kSegmentShift;
  int lo = 0, hi = i;
  while (lo < hi) {
    const int mid = (lo + hi) >> 1;
    if (sorted[mid] < target) lo = mid + 1; else hi = mid;
  }
  const int l = ko::LevelOfSegment(P, seg);
  flags[i] = (i - lo) < P.level[l].per_cell ? 1 : 0;
}

__global__ void __launch_bounds__(kDescribeWarps * 32)
    DescribeKernel(ko::Pyramid P, const std::uint8_t* __restrict__ pyr, const std::uint8_t* __restrict__ smooth,
                   const Test* __restrict__ tests, const std::uint64_t* __restrict__ selected,
                   const int* __restrict__ num_selected, int max_features, Keypoint* __restrict__ kp_out,
                   std::uint32_t* __restrict__ desc_out, int* __restrict__ out_count) {
  const int lane = threadIdx.x & 31;
  const int i = blockIdx.x * kDescribeWarps + (threadIdx.x >> 5);
  const int n = min(*num_selected, max_features);
  if (i == 0 && lane == 0) *out_count = n;
  if (i >= n) return;
  const std::uint64_t key = selected[i];
  const int l = ko::LevelOfSegment(P, ko::KeySegment(key));
  const ko::Level& L = P.level[l];
  const int pix = ko::KeyPixel(key);
  const int x = pix % L.width, y = pix / L.width;
  const std::uint8_t* img = pyr + L.offset;
  long long m10 = 0, m01 = 0;
  if (lane < 2 * ko::kPatchRadius + 1) ko::MomentRow(img, L.width, x, y, lane - ko::kPatchRadius, &m10, &m01);
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) {
    m10 += __shfl_down_sync(0xffffffffu, m10, o);
    m01 += __shfl_down_sync(0xffffffffu, m01, o);
  }
  int bin = 0;
  float angle = 0;
  if (lane == 0) bin = ko::AngleBin(m10, m01, &angle);
  bin = __shfl_sync(0xffffffffu, bin, 0);
  const std::uint8_t* sm = smooth + L.offset;
  const Test* tb = tests + static_cast<std::size_t>(bin) * ko::kBits;
  std::uint32_t mine = 0;
#pragma unroll
  for (int wd = 0; wd < ko::kWords; ++wd) {
    const unsigned bit = ko::TestBit(sm, L.width, x, y, tb[wd * 32 + lane]);
    const std::uint32_t word = __ballot_sync(0xffffffffu, bit != 0);
    if (lane == wd) mine = word;
  }
  if (lane < ko::kWords) desc_out[static_cast<std::size_t>(i) * ko::kWords + lane] = mine;
  if (lane == 0) {
    Keypoint kp;
    kp.x = (static_cast<float>(x) + 0.5f) * L.scale_x - 0.5f;
    kp.y = (static_cast<float>(y) + 0.5f) * L.scale_y - 0.5f;
    kp.angle_deg = angle;
    kp.response = static_cast<float>(ko::HarrisResponse(img, L.width, x, y));
    kp.level = l;
    kp.level_x = x;
    kp.level_y = y;
    kp_out[i] = kp;
  }
}

// blockIdx.y = 0: queries A over trains B into ab; 1: queries B over trains A into ba.
__global__ void __launch_bounds__(kMatchThreads)
    MatchKernel(const std::uint32_t* __restrict__ da, int na, const std::uint32_t* __restrict__ db, int nb,
                BestMatch* __restrict__ ab, BestMatch* __restrict__ ba) {
  __shared__ std::uint32_t tile[kMatchThreads][ko::kWords + 1];
  const bool rev = blockIdx.y == 1;
  const std::uint32_t* q = rev ? db : da;
  const std::uint32_t* t = rev ? da : db;
  const int nq = rev ? nb : na, nt = rev ? na : nb;
  BestMatch* out = rev ? ba : ab;
  const int i = blockIdx.x * kMatchThreads + threadIdx.x;
  if (blockIdx.x * kMatchThreads >= nq) return;  // whole block idle (uniform)
  std::uint32_t mine[ko::kWords];
#pragma unroll
  for (int k = 0; k < ko::kWords; ++k) mine[k] = i < nq ? q[static_cast<std::size_t>(i) * ko::kWords + k] : 0u;
  int best = kNoSecond, second = kNoSecond, idx = -1;
  for (int base = 0; base < nt; base += kMatchThreads) {
    const int m = min(kMatchThreads, nt - base);
    __syncthreads();
    for (int e = threadIdx.x; e < m * ko::kWords; e += kMatchThreads)
      tile[e / ko::kWords][e % ko::kWords] = t[static_cast<std::size_t>(base) * ko::kWords + e];
    __syncthreads();
    for (int j = 0; j < m; ++j) {
      int d = 0;
#pragma unroll
      for (int k = 0; k < ko::kWords; ++k) d += __popc(mine[k] ^ tile[j][k]);
      if (d < best) {
        second = best;
        best = d;
        idx = base + j;
      } else if (d < second) {
        second = d;
      }
    }
  }
  if (i < nq) out[i] = BestMatch{idx, best, second};
}

}  // namespace

Status Detect(const Context& ctx, const DetectArgs& args, std::unique_ptr<Workspace>* ws_ptr, DetectResult* out) {
  if (!*ws_ptr) *ws_ptr = std::make_unique<CudaWorkspace>();
  auto& ws = static_cast<CudaWorkspace&>(**ws_ptr);
  const Pyramid& P = *args.pyramid;
  out->keypoints.clear();
  out->descriptors.clear();
  out->device.reset();
  if (P.num_levels == 0) return Status::Ok();
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t st = StreamOf(ctx);
  const std::size_t total = static_cast<std::size_t>(P.total_pixels);
  // Strict NMS leaves at most one candidate per 2 x 2 block: this capacity never overflows.
  std::size_t capacity = 0;
  for (int l = 0; l < P.num_levels; ++l)
    capacity += static_cast<std::size_t>((P.level[l].width + 1) / 2) * ((P.level[l].height + 1) / 2);
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.pyr, total));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.smooth, total));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.score, total));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.keys, capacity));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.sorted, capacity));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.selected, capacity));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.flags, capacity));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.counters, 4));
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.keypoints, static_cast<std::size_t>(args.max_features)));
  if (ws.tests.empty()) {
    NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.tests, static_cast<std::size_t>(ko::kAngleBins) * ko::kBits));
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpy(ws.tests.data(), args.tests,
                                           static_cast<std::size_t>(ko::kAngleBins) * ko::kBits * sizeof(Test),
                                           cudaMemcpyHostToDevice));
  }
  if (capacity != ws.capacity) {
    std::size_t a = 0, b = 0;
    NRSLAM_CUDA_RETURN_IF_ERROR(cubw::DeviceRadixSort::SortKeys(nullptr, a, ws.keys.data(), ws.sorted.data(),
                                                               static_cast<int>(capacity), 0, 64, st));
    NRSLAM_CUDA_RETURN_IF_ERROR(cubw::DeviceSelect::Flagged(nullptr, b, ws.sorted.data(), ws.flags.data(),
                                                           ws.selected.data(), ws.counters.data() + 1,
                                                           static_cast<int>(capacity), st));
    ws.cub_bytes = std::max(a, b);
    NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.cub_temp, ws.cub_bytes));
    ws.capacity = capacity;
  }
  // Per-image descriptor buffer (kept by the result for Match).
  auto dev = std::make_shared<DeviceDescriptors>();
  {
    auto words = DescriptorPool::Acquire(
        ws.descriptor_pool, static_cast<std::size_t>(args.max_features) * ko::kWords * sizeof(std::uint32_t));
    if (!words.ok()) return words.status();
    dev->words = std::move(words).value();
  }
  dev->owner = static_cast<const Workspace*>(&ws);  // compared with the base pointer the NativeOrb holds
  const std::size_t nkp = static_cast<std::size_t>(args.max_features);
  const std::size_t kp_bytes = nkp * sizeof(Keypoint), desc_bytes = nkp * ko::kWords * sizeof(std::uint32_t);
  NRSLAM_RETURN_IF_ERROR(ws.HostBytes(16 + kp_bytes + desc_bytes));

  const ko::Level& l0 = P.level[0];
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(ws.pyr.data(), args.gray, static_cast<std::size_t>(l0.width) * l0.height,
                                              cudaMemcpyHostToDevice, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(ws.counters.data(), 0, 4 * sizeof(int), st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemsetAsync(ws.keys.data(), 0xFF, capacity * sizeof(std::uint64_t), st));
  for (int l = 1; l < P.num_levels; ++l) {
    const ko::Level& s = P.level[l - 1];
    const ko::Level& d = P.level[l];
    const dim3 block(32, 8), grid((d.width + 31) / 32, (d.height + 7) / 8);
    PyramidKernel<<<grid, block, 0, st>>>(ws.pyr.data() + s.offset, s.width, s.height, ws.pyr.data() + d.offset,
                                          d.width, d.height, d.inv_x16, d.inv_y16);
    NRSLAM_CUDA_CHECK_LAUNCH();
  }
  const dim3 block(kTileW, kTileH), grid((l0.width + kTileW - 1) / kTileW, (l0.height + kTileH - 1) / kTileH,
                                         P.num_levels);
  SmoothFastKernel<<<grid, block, 0, st>>>(P, ws.pyr.data(), ws.smooth.data(), ws.score.data(), args.fast_threshold);
  NRSLAM_CUDA_CHECK_LAUNCH();
  CandidateKernel<<<grid, block, 0, st>>>(P, ws.pyr.data(), ws.score.data(), ws.keys.data(), ws.counters.data(),
                                          static_cast<int>(capacity));
  NRSLAM_CUDA_CHECK_LAUNCH();
  std::size_t bytes = ws.cub_bytes;
  NRSLAM_CUDA_RETURN_IF_ERROR(cubw::DeviceRadixSort::SortKeys(ws.cub_temp.data(), bytes, ws.keys.data(),
                                                             ws.sorted.data(), static_cast<int>(capacity), 0, 64, st));
  FlagKernel<<<static_cast<unsigned>((capacity + 255) / 256), 256, 0, st>>>(P, ws.sorted.data(), ws.counters.data(),
                                                                             static_cast<int>(capacity), ws.flags.data());
  NRSLAM_CUDA_CHECK_LAUNCH();
  bytes = ws.cub_bytes;
  NRSLAM_CUDA_RETURN_IF_ERROR(cubw::DeviceSelect::Flagged(ws.cub_temp.data(), bytes, ws.sorted.data(), ws.flags.data(),
                                                         ws.selected.data(), ws.counters.data() + 1,
                                                         static_cast<int>(capacity), st));
  DescribeKernel<<<static_cast<unsigned>((nkp + kDescribeWarps - 1) / kDescribeWarps), kDescribeWarps * 32, 0, st>>>(
      P, ws.pyr.data(), ws.smooth.data(), ws.tests.data(), ws.selected.data(), ws.counters.data() + 1,
      args.max_features, ws.keypoints.data(), dev->words.get(), ws.counters.data() + 2);
  NRSLAM_CUDA_CHECK_LAUNCH();
  auto* h = static_cast<std::uint8_t*>(ws.host.get());
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(h, ws.counters.data() + 2, sizeof(int), cudaMemcpyDeviceToHost, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(h + 16, ws.keypoints.data(), kp_bytes, cudaMemcpyDeviceToHost, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(
      cudaMemcpyAsync(h + 16 + kp_bytes, dev->words.get(), desc_bytes, cudaMemcpyDeviceToHost, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(st));
  int n = 0;
  std::memcpy(&n, h, sizeof(int));
  n = std::max(0, std::min(n, args.max_features));
  out->keypoints.resize(n);
  out->descriptors.resize(n);
  if (n > 0) {
    std::memcpy(out->keypoints.data(), h + 16, n * sizeof(Keypoint));
    std::memcpy(out->descriptors.data(), h + 16 + kp_bytes, n * sizeof(Descriptor));
  }
  dev->count = n;
  out->device = std::move(dev);
  return Status::Ok();
}

Status Match(const Context& ctx, const DeviceDescriptors& a, const DeviceDescriptors& b, std::unique_ptr<Workspace>* ws_ptr,
             BestMatch* ab, BestMatch* ba) {
  if (!*ws_ptr) return FailedPrecondition("native ORB CUDA match without a workspace");
  auto& ws = static_cast<CudaWorkspace&>(**ws_ptr);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(ctx.cuda_device()));
  cudaStream_t st = StreamOf(ctx);
  const int na = a.count, nb = b.count;
  NRSLAM_RETURN_IF_ERROR(Grow(ctx, &ws.best, static_cast<std::size_t>(na + nb)));
  const std::size_t bytes = static_cast<std::size_t>(na + nb) * sizeof(BestMatch);
  NRSLAM_RETURN_IF_ERROR(ws.HostBytes(bytes));
  const int nq = std::max(na, nb);
  const dim3 grid((nq + kMatchThreads - 1) / kMatchThreads, ba != nullptr ? 2 : 1);
  MatchKernel<<<grid, kMatchThreads, 0, st>>>(a.words.get(), na, b.words.get(), nb, ws.best.data(),
                                              ws.best.data() + na);
  NRSLAM_CUDA_CHECK_LAUNCH();
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(ws.host.get(), ws.best.data(), bytes, cudaMemcpyDeviceToHost, st));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(st));
  const auto* h = static_cast<const BestMatch*>(ws.host.get());
  std::memcpy(ab, h, na * sizeof(BestMatch));
  if (ba != nullptr) std::memcpy(ba, h + na, nb * sizeof(BestMatch));
  return Status::Ok();
}

}  // namespace nrslam::backends::orb::cuda
