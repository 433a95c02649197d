// Fast CPU stereo kernel: driver, buffers and run-time dispatch over the instruction-set levels
// of stereo_cpu_fast_kernel.inc (generic 16-byte vectors, AVX2, AVX-512 with BITALG/VBMI).
#include "backends/cpu/stereo_cpu_fast.hpp"

#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <thread>
#include <ctime>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define NRSLAM_STEREO_X86 1
#else
#define NRSLAM_STEREO_X86 0
#endif

#include "context_impl.hpp"

namespace nrslam::backends::cpu {
namespace fast {

constexpr int kBlockRows = 8;
constexpr int kMaxVW = 64;

// 64-byte aligned, zero-initialised bytes; re-allocated (and zeroed) only when growing.
struct AlignedBytes {
  std::vector<std::uint8_t> raw;
  std::uint8_t* ptr = nullptr;
  void Resize(std::size_t n) {
    if (raw.size() < n + 64) raw.assign(n + 64, 0);
    ptr = raw.data() + ((64 - reinterpret_cast<std::uintptr_t>(raw.data()) % 64) % 64);
  }
  template <class T>
  T* as() {
    return reinterpret_cast<T*>(ptr);
  }
};

struct FastGeometry {
  int width = 0, height = 0, num_disp = 0, min_disp = 0;
  int dv = 0;  // num_disp rounded up to the vector width
  int nc = 0;  // vectors per pixel
  int p1 = 0, big = 0;
  int roff = 0, rlen = 0;  // reversed right planes: row length and offset
  std::size_t lplane_stride = 0, rplane_stride = 0;
  int block_rows = kBlockRows, nblocks = 0;
  alignas(64) std::uint8_t keep_last[kMaxVW];  // 0xFF on the real lanes of the last vector
  alignas(64) std::uint8_t big_last[kMaxVW];   // big on its padding lanes
  const std::uint16_t* pad16 = nullptr;        // dv entries: 0xFFFF on padding lanes
  alignas(64) std::uint8_t iota8[kMaxVW];      // 0, 1, 2, ...
  alignas(64) std::int16_t iota16[kMaxVW / 2];
  std::int16_t p2_lut[256];  // kernels::EdgeP2 of every grey difference
};

struct FastBuffers {
  std::uint8_t* lplanes;   // h x w x 8: the census bytes of each left pixel together
  std::uint8_t* rplanes;   // 8 x (h x rlen), reversed
  std::uint8_t* flags;     // h x w
  int* bu_pm;              // w
  const std::uint8_t* td_prev;  // top-down path state of the row above the block (previous block's buffer)
  int* td_pm;
  std::uint8_t* ckpt;      // nblocks x w x dv: bottom-up path at the top row of every block
  int* ckpt_pm;            // nblocks x w
  std::uint8_t* blk_cost;  // block_rows x w x dv
  std::uint8_t* blk_td;
  std::uint8_t* blk_bu;
};

// Work buffers of one row of pass 2b.
struct RowBuffers {
  std::uint8_t* rl;         // w x dv, right-to-left path costs of the row
  std::int16_t* rk;         // w, right-view disparity index by j = (w - 1) - xr
  std::int32_t* wv;         // 5 x wv_stride: best, c1, c2 (0xFFFF = none), S(best - 1), S(best + 1)
  std::size_t wv_stride;    // w rounded up to 16
  float* disp;              // wv_stride each: the row's disparity, confidence, uniqueness
  float* conf;
  std::int32_t* uniq;
  std::int32_t* comb;       // w: right-view disparity index by xr, or kRightRejected (saturated)
};

// Per-thread row buffers for kRows rows.
struct RowScratch {
  static constexpr int kRows = 2;
  AlignedBytes bytes[kRows];
  std::vector<std::int16_t> rk[kRows];
  std::vector<std::int32_t> wv[kRows], uniq[kRows], comb[kRows];
  std::vector<float> disp[kRows], conf[kRows];
  RowBuffers rows[kRows];
  RowBuffers* ptrs[kRows] = {};
  void Prepare(int width, int dv, int vw) {
    const std::size_t rl_bytes = static_cast<std::size_t>(width) * dv;
    const std::size_t stride = (static_cast<std::size_t>(width) + 15) / 16 * 16;
    for (int i = 0; i < kRows; ++i) {
      bytes[i].Resize(rl_bytes);
      rows[i].rl = bytes[i].ptr;
      rk[i].resize(static_cast<std::size_t>(width) + vw);
      wv[i].resize(5 * stride);
      uniq[i].resize(stride);
      comb[i].resize(stride);
      disp[i].resize(stride);
      conf[i].resize(stride);
      rows[i].rk = rk[i].data();
      rows[i].wv = wv[i].data();
      rows[i].wv_stride = stride;
      rows[i].disp = disp[i].data();
      rows[i].conf = conf[i].data();
      rows[i].uniq = uniq[i].data();
      rows[i].comb = comb[i].data();
      ptrs[i] = &rows[i];
    }
  }
};

struct Frame {
  const FastGeometry* g;
  const kernels::StereoParams* p;
  const StereoFrame* f;
  FastBuffers* b;
};

struct Workspace {
  AlignedBytes lplanes, rplanes, ckpt, blk_cost, pad16;
  std::vector<AlignedBytes> lane_blocks;  // block buffers of each thread's loop
  std::vector<std::vector<int>> lane_bu_pm;  // and their bottom-up minima
  std::vector<int> bu_pm, td_pm, ckpt_pm;
  tbb::enumerable_thread_specific<RowScratch> scratch;
};

using KernelCensusRow = void (*)(const Frame&, int, int*, std::uint8_t*);
using KernelBottomUp = void (*)(const Frame&, int, int, std::uint8_t*);
// Parts of the block vertical pass (BlockVerticalT).
constexpr int kVertAll = 0, kVertCostBu = 1, kVertTd = 2;
using KernelBlockVertical = void (*)(const Frame&, int, int, int, int, int, int);
using KernelBlockRows = void (*)(const Frame&, int, int, int, RowBuffers* const*);
struct KernelTable {
  int vw;
  KernelCensusRow census_row;
  KernelBottomUp bottom_up;
  KernelBlockVertical block_vertical;
  KernelBlockRows block_rows;
};

}  // namespace fast

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wpsabi"
// GCC 12 reports its own AVX-512 intrinsics (_mm512_extracti64x4_epi64 and friends) as using an
// uninitialised value once inlined here (maybe- and definitely-uninitialised); a false positive.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC diagnostic ignored "-Wuninitialized"

namespace fast::generic {
#define NRSLAM_VW 16
#define NRSLAM_LEVEL 0
#include "backends/cpu/stereo_cpu_fast_kernel.inc"
#undef NRSLAM_VW
#undef NRSLAM_LEVEL
constexpr KernelTable kTable = {VW, &CensusRow, &BottomUpCheckpoints, &BlockVertical, &BlockRows};
}  // namespace fast::generic

#if NRSLAM_STEREO_X86
#pragma GCC push_options
#pragma GCC target("avx2,popcnt")
namespace fast::avx2 {
#define NRSLAM_VW 32
#define NRSLAM_LEVEL 1
#include "backends/cpu/stereo_cpu_fast_kernel.inc"
#undef NRSLAM_VW
#undef NRSLAM_LEVEL
constexpr KernelTable kTable = {VW, &CensusRow, &BottomUpCheckpoints, &BlockVertical, &BlockRows};
}  // namespace fast::avx2
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,popcnt,avx512f,avx512bw,avx512vl,avx512dq,avx512vbmi,avx512bitalg")
namespace fast::avx512 {
#define NRSLAM_VW 64
#define NRSLAM_LEVEL 2
#include "backends/cpu/stereo_cpu_fast_kernel.inc"
#undef NRSLAM_VW
#undef NRSLAM_LEVEL
constexpr KernelTable kTable = {VW, &CensusRow, &BottomUpCheckpoints, &BlockVertical, &BlockRows};
}  // namespace fast::avx512
#pragma GCC pop_options
#endif

#pragma GCC diagnostic pop

bool StereoCpuKernelSupported(StereoCpuKernel k) {
  switch (k) {
    case StereoCpuKernel::kReference:
    case StereoCpuKernel::kGeneric: return true;
#if NRSLAM_STEREO_X86
    case StereoCpuKernel::kAvx2: return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("popcnt");
    case StereoCpuKernel::kAvx512:
      return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("avx512f") &&
             __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl") &&
             __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vbmi") &&
             __builtin_cpu_supports("avx512bitalg");
#endif
    default: return false;
  }
}

std::string_view ToString(StereoCpuKernel k) {
  switch (k) {
    case StereoCpuKernel::kReference: return "reference";
    case StereoCpuKernel::kGeneric: return "generic";
    case StereoCpuKernel::kAvx2: return "avx2";
    case StereoCpuKernel::kAvx512: return "avx512";
  }
  return "unknown";
}

StereoCpuKernel SelectStereoCpuKernel(const kernels::StereoParams& p, int num_paths) {
  if (num_paths != 4 || p.p1 + p.p2 + kernels::kMaxCensusCost >= 255) return StereoCpuKernel::kReference;
  StereoCpuKernel want = StereoCpuKernel::kAvx512;
  if (const char* env = std::getenv("NRSLAM_STEREO_CPU_KERNEL")) {
    const std::string e(env);
    if (e == "reference") return StereoCpuKernel::kReference;
    if (e == "generic") want = StereoCpuKernel::kGeneric;
    if (e == "avx2") want = StereoCpuKernel::kAvx2;
  }
  for (int k = static_cast<int>(want); k > 0; --k)
    if (StereoCpuKernelSupported(static_cast<StereoCpuKernel>(k))) return static_cast<StereoCpuKernel>(k);
  // Without AVX2 the generic 16-byte kernel is slower than the reference kernel on x86-64 (its
  // byte shuffles have no SSE2 instructions); it runs only when asked for.
  if (want != StereoCpuKernel::kGeneric && NRSLAM_STEREO_X86) return StereoCpuKernel::kReference;
  return StereoCpuKernel::kGeneric;
}

namespace fast {
// NRSLAM_STEREO_PROFILE=wall: the normal schedule, with the wall time of every phase and, per
// thread (TBB slot), the time spent in it working and (block loop) waiting, printed to stderr.
struct WallProfile {
  static constexpr int kMaxSlots = 64;
  static constexpr int kPhases = 5;  // census, checkpoint, block loop: vertical, rows, waiting
  double busy[kPhases][kMaxSlots] = {};
  double cpu[kMaxSlots] = {};  // thread CPU time of the busy parts (phases 0-3), all phases together
  double phase_wall[3] = {};
  static double Now() {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
  }
  static int Slot() {
    const int s = tbb::this_task_arena::current_thread_index();
    return s >= 0 && s < kMaxSlots ? s : 0;
  }
  static double ThreadCpu() {
    timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
  }
  void Add(int phase, double t0) { busy[phase][Slot()] += Now() - t0; }
  void AddCpu(double c0) { cpu[Slot()] += ThreadCpu() - c0; }
  void Print(int slots) const {
    std::fprintf(stderr, "stereo fast wall: census %.2f checkpoint %.2f blocks %.2f ms;", phase_wall[0],
                 phase_wall[1], phase_wall[2]);
    for (int s = 0; s < std::min(slots, kMaxSlots); ++s)
      std::fprintf(stderr, " [t%d census %.2f ckpt %.2f vert %.2f rows %.2f wait %.2f busy-cpu %.2f]", s, busy[0][s],
                   busy[1][s], busy[2][s], busy[3][s], busy[4][s], cpu[s]);
    std::fprintf(stderr, "\n");
  }
};
}  // namespace fast

Status ComputeStereoFast(const Context& ctx, const kernels::StereoParams& p, const StereoFrame& f,
                         StereoWorkspace* ws, StereoCpuKernel level) {
  using namespace fast;
  const KernelTable* kt = &generic::kTable;
#if NRSLAM_STEREO_X86
  if (level == StereoCpuKernel::kAvx2) kt = &avx2::kTable;
  if (level == StereoCpuKernel::kAvx512) kt = &avx512::kTable;
#endif
  const int vw = kt->vw;
  if (!ws->cpu_fast) ws->cpu_fast = std::make_shared<Workspace>();
  Workspace& w = *static_cast<Workspace*>(ws->cpu_fast.get());

  FastGeometry g;
  g.width = p.width;
  g.height = p.height;
  g.num_disp = p.num_disp;
  g.min_disp = p.min_disp;
  g.dv = (p.num_disp + vw - 1) / vw * vw;
  g.nc = g.dv / vw;
  g.p1 = p.p1;
  g.big = 255 - p.p1;
  g.roff = std::max(0, -p.min_disp);
  g.rlen = g.roff + p.width + std::max(0, p.min_disp) + g.dv + vw;
  g.lplane_stride = static_cast<std::size_t>(p.width) * p.height;
  g.rplane_stride = static_cast<std::size_t>(g.rlen) * p.height;
  g.nblocks = (p.height + kBlockRows - 1) / kBlockRows;
  for (int l = 0; l < kMaxVW; ++l) g.iota8[l] = static_cast<std::uint8_t>(l);
  for (int l = 0; l < kMaxVW / 2; ++l) g.iota16[l] = static_cast<std::int16_t>(l);
  for (int d = 0; d < 256; ++d) g.p2_lut[d] = static_cast<std::int16_t>(kernels::EdgeP2(p.p1, p.p2, p.p2_gamma, d, 0));
  for (int l = 0; l < kMaxVW; ++l) {
    const bool real = (g.nc - 1) * vw + l < p.num_disp;
    g.keep_last[l] = real ? 0xFF : 0;
    g.big_last[l] = real ? 0 : static_cast<std::uint8_t>(g.big);
  }
  w.pad16.Resize(static_cast<std::size_t>(g.dv) * 2);
  for (int k = 0; k < g.dv; ++k) w.pad16.as<std::uint16_t>()[k] = k < p.num_disp ? 0 : 0xFFFF;
  g.pad16 = w.pad16.as<std::uint16_t>();

  const std::size_t npix = static_cast<std::size_t>(p.width) * p.height;
  const std::size_t rowvol = static_cast<std::size_t>(p.width) * g.dv;
  NRSLAM_RETURN_IF_ERROR(ws->flags.Resize(npix));
  w.lplanes.Resize(8 * g.lplane_stride);
  w.rplanes.Resize(8 * g.rplane_stride);
  w.ckpt.Resize(rowvol * g.nblocks);
  // Two sets (even and odd blocks, so that the rows of one block and the vertical pass of the
  // next can run at the same time) of the three block buffers in one allocation, staggered by
  // 1 KiB + 64 bytes so that their elements of one pixel do not share the low address bits (4K
  // aliasing of loads and stores).
  const std::size_t blk_bytes = (rowvol * kBlockRows + 1088 + 63) / 64 * 64;
  w.blk_cost.Resize(6 * (blk_bytes + 1088));
  w.bu_pm.resize(p.width);
  w.td_pm.resize(p.width);
  w.ckpt_pm.resize(static_cast<std::size_t>(p.width) * g.nblocks);

  FastBuffers b;
  b.lplanes = w.lplanes.ptr;
  b.rplanes = w.rplanes.ptr;
  b.flags = ws->flags.data();
  b.bu_pm = w.bu_pm.data();
  b.td_prev = nullptr;
  b.td_pm = w.td_pm.data();
  b.ckpt = w.ckpt.ptr;
  b.ckpt_pm = w.ckpt_pm.data();
  FastBuffers bs[2] = {b, b};
  for (int i = 0; i < 2; ++i) {
    bs[i].blk_cost = w.blk_cost.ptr + (3 * i) * (blk_bytes + 1088);
    bs[i].blk_td = w.blk_cost.ptr + (3 * i + 1) * (blk_bytes + 1088);
    bs[i].blk_bu = w.blk_cost.ptr + (3 * i + 2) * (blk_bytes + 1088);
  }
  const Frame frs[2] = {{&g, &p, &f, &bs[0]}, {&g, &p, &f, &bs[1]}};
  const Frame& fr = frs[0];

  const char* const profile_env = std::getenv("NRSLAM_STEREO_PROFILE");  // read per call (tests set it)
  const bool kWall = profile_env != nullptr && std::string(profile_env) == "wall";
  const bool kProfile = profile_env != nullptr && !kWall;
  std::unique_ptr<WallProfile> wp(kWall ? new WallProfile : nullptr);
  int wall_slots = 1;
  // Thread CPU time of the calling thread (with one thread: the whole work, unaffected by load).
  auto now = [] {
    timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
  };
  double t_census = 0, t_bu = 0, t_vert = 0, t_rows = 0;
  auto since = [&](double t0) { return now() - t0; };
  ctx.impl().Run([&] {
    auto t0 = now();
    double w0 = wp ? WallProfile::Now() : 0;
    wall_slots = tbb::this_task_arena::max_concurrency();
    tbb::parallel_for(tbb::blocked_range<int>(0, p.height, 4), [&](const auto& r) {
      const double c0 = wp ? WallProfile::Now() : 0, u0 = wp ? WallProfile::ThreadCpu() : 0;
      // Not zeroed (written before they are read).
      const std::unique_ptr<int[]> colsum(new int[p.width + 2 * kernels::kPadX]);
      const std::unique_ptr<std::uint8_t[]> rtmp(new std::uint8_t[8 * static_cast<std::size_t>(p.width)]);
      for (int y = r.begin(); y < r.end(); ++y) kt->census_row(fr, y, colsum.get(), rtmp.get());
      if (wp) {
        wp->Add(0, c0);
        wp->AddCpu(u0);
      }
    });
    t_census = since(t0);
    if (wp) {
      wp->phase_wall[0] = WallProfile::Now() - w0;
      w0 = WallProfile::Now();
    }
    t0 = now();
    constexpr int kColumnGrain = 32;
    // Wide column strips for the checkpoint pass (two per thread): each row of a strip starts
    // with loads that miss the caches (census planes of a new row), which narrow strips pay
    // often (1 thread, CPU time of the pass: strips of 32 columns 1.2-1.3x those of 320-640).
    const int lanes_now = std::max(1, tbb::this_task_arena::max_concurrency());
    const int strip_unit = 2 * lanes_now * kColumnGrain;
    const int bu_grain = std::max(kColumnGrain, (p.width + strip_unit - 1) / strip_unit * kColumnGrain);
    tbb::parallel_for(tbb::blocked_range<int>(0, p.width, bu_grain), [&](const auto& r) {
      const double c0 = wp ? WallProfile::Now() : 0, u0 = wp ? WallProfile::ThreadCpu() : 0;
      AlignedBytes tmp;
      tmp.Resize(static_cast<std::size_t>(g.dv) + 64);
      kt->bottom_up(fr, r.begin(), r.end(), tmp.ptr);
      if (wp) {
        wp->Add(1, c0);
        wp->AddCpu(u0);
      }
    });
    t_bu = since(t0);
    if (wp) {
      wp->phase_wall[1] = WallProfile::Now() - w0;
      w0 = WallProfile::Now();
    }
    auto block_y = [&](int blk, int* y0, int* y1) {
      *y0 = blk * kBlockRows;
      *y1 = std::min(p.height, *y0 + kBlockRows);
    };
    auto vertical = [&](int blk, int xa, int xb) {
      int y0, y1;
      block_y(blk, &y0, &y1);
      kt->block_vertical(frs[blk & 1], blk, y0, y1, xa, xb, kVertAll);
    };
    auto rows = [&](int blk, int ya, int yb) {
      int y0, y1;
      block_y(blk, &y0, &y1);
      RowScratch& s = w.scratch.local();
      s.Prepare(p.width, g.dv, vw);
      kt->block_rows(frs[blk & 1], y0, ya, yb, s.ptrs);
    };
    if (kProfile) {  // the passes one after the other, to time them
      for (int blk = 0; blk < g.nblocks; ++blk) {
        int y0, y1;
        block_y(blk, &y0, &y1);
        if (blk > 0) bs[blk & 1].td_prev = bs[(blk - 1) & 1].blk_td + (kBlockRows - 1) * rowvol;
        t0 = now();
        tbb::parallel_for(tbb::blocked_range<int>(0, p.width, kColumnGrain),
                          [&](const auto& r) { vertical(blk, r.begin(), r.end()); });
        t_vert += since(t0);
        t0 = now();
        tbb::parallel_for(tbb::blocked_range<int>(y0, y1, 2), [&](const auto& r) { rows(blk, r.begin(), r.end()); });
        t_rows += since(t0);
      }
    } else {
      // Blocks are claimed in order by one loop per thread; a loop runs the costs and bottom-up
      // path of its block (all columns) at once, its top-down path as soon as the previous
      // block's is done (the top-down state is handed on), then the rows of its block, so that
      // the block buffers stay in the cache of the core that wrote them and the passes of
      // different blocks overlap (only the top-down paths form a chain: a loop preempted in
      // its costs or bottom-up path holds nobody up). A loop
      // waits only for a block already claimed by a running loop, so this cannot dead-lock,
      // whatever number of threads runs the loops.
      const int lanes = std::max(1, tbb::this_task_arena::max_concurrency());
      if (static_cast<int>(w.lane_blocks.size()) < lanes) w.lane_blocks.resize(lanes);
      std::vector<FastBuffers> lane_bufs(lanes, b);
      if (static_cast<int>(w.lane_bu_pm.size()) < lanes) w.lane_bu_pm.resize(lanes);
      for (int i = 0; i < lanes; ++i) {
        w.lane_bu_pm[i].resize(p.width);
        lane_bufs[i].bu_pm = w.lane_bu_pm[i].data();
        w.lane_blocks[i].Resize(3 * (blk_bytes + 1088));
        lane_bufs[i].blk_cost = w.lane_blocks[i].ptr;
        lane_bufs[i].blk_td = w.lane_blocks[i].ptr + (blk_bytes + 1088);
        lane_bufs[i].blk_bu = w.lane_blocks[i].ptr + 2 * (blk_bytes + 1088);
      }
      std::atomic<int> next_block{0}, vertical_done{0};
      const std::uint8_t* last_td = nullptr;  // the last top-down row of the latest vertical pass
      tbb::parallel_for(tbb::blocked_range<int>(0, lanes, 1), [&](const auto& r) {
        for (int lane = r.begin(); lane < r.end(); ++lane) {
          const Frame lf{&g, &p, &f, &lane_bufs[lane]};
          for (int blk = next_block.fetch_add(1); blk < g.nblocks; blk = next_block.fetch_add(1)) {
            int y0, y1;
            block_y(blk, &y0, &y1);
            double c0 = wp ? WallProfile::Now() : 0, u0 = wp ? WallProfile::ThreadCpu() : 0;
            // Costs and bottom-up path of the block (its own buffers, from its checkpoint) before
            // waiting: only the top-down path is handed on from block to block.
            kt->block_vertical(lf, blk, y0, y1, 0, p.width, kVertCostBu);
            if (wp) {
              wp->Add(2, c0);
              wp->AddCpu(u0);
              c0 = WallProfile::Now();
            }
            while (vertical_done.load(std::memory_order_acquire) < blk) std::this_thread::yield();
            if (wp) {
              wp->Add(4, c0);
              u0 = WallProfile::ThreadCpu();
              c0 = WallProfile::Now();
            }
            // The previous block's top-down buffer is not written again before this pass is done:
            // its loop waits for it before its next top-down pass (its costs and bottom-up pass
            // write other buffers).
            lane_bufs[lane].td_prev = last_td;
            kt->block_vertical(lf, blk, y0, y1, 0, p.width, kVertTd);
            last_td = lane_bufs[lane].blk_td + (kBlockRows - 1) * rowvol;
            vertical_done.store(blk + 1, std::memory_order_release);
            if (wp) {
              wp->Add(2, c0);
              c0 = WallProfile::Now();
            }
            RowScratch& s = w.scratch.local();
            s.Prepare(p.width, g.dv, vw);
            kt->block_rows(lf, y0, y0, y1, s.ptrs);
            if (wp) {
              wp->Add(3, c0);
              wp->AddCpu(u0);
            }
          }
        }
      });
      if (wp) wp->phase_wall[2] = WallProfile::Now() - w0;
    }
  });
  if (wp) wp->Print(wall_slots);
  if (kProfile)
    std::fprintf(stderr, "stereo fast %s: census %.2f bottom-up %.2f vertical %.2f rows %.2f ms\n",
                 std::string(ToString(level)).c_str(), t_census, t_bu, t_vert, t_rows);
  return Status::Ok();
}

}  // namespace nrslam::backends::cpu
