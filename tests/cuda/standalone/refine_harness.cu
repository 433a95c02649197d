// Stand-alone CPU-vs-CUDA check and timing of the refinement solver's persistent kernel, for a GPU
// machine that has the CUDA toolkit but not the library's dependencies (TBB, OpenCV, Ceres).
// It includes the kernel (src/backends/cuda/refine_cuda_kernel.cuh) and the CPU oracle
// (src/backends/cpu/refine_cpu_solver.hpp, run serially here) directly. Build and run:
//   nvcc -O3 -std=c++17 -arch=sm_90 --expt-relaxed-constexpr -I include -I src -I src/core \
//        -I tests/cuda/standalone/include tests/cuda/standalone/refine_harness.cu -o refine_harness
//   ./refine_harness
// The library's own CUDA test is tests/cuda/test_gn_solver_cuda.cpp (nrslam_cuda_tests).
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <string>
#include <vector>

#include "backends/cpu/refine_cpu_solver.hpp"
#include "backends/cuda/refine_cuda_kernel.cuh"
#include "slam/synthetic_refine.hpp"

using namespace nrslam;
using namespace nrslam::slam;

// The library's pool (device_pool.cuh) lives in cuda_runtime.cu; the harness allocates from the
// runtime's default pool.
cudaError_t nrslam::backends::cuda::PoolMallocAsync(void** ptr, std::size_t bytes, cudaStream_t stream) {
  return cudaMallocAsync(ptr, bytes, stream);
}

struct Serial {
  template <typename F>
  void operator()(int chunks, F&& f) const {
    for (int c = 0; c < chunks; ++c) f(c);
  }
};

static double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

int main() {
  cudaFree(nullptr);
  cudaDeviceProp prop{};
  cudaGetDeviceProperties(&prop, 0);
  std::printf("device: %s\n", prop.name);
  cudaStream_t stream;
  cudaStreamCreateWithFlags(&stream, cudaStreamNonBlocking);
  struct Case {
    const char* name;
    int nx, ny, matches;
    double outliers, huber;
    PoseHandling ph;
    int pcg;
  };
  const Case cases[] = {
      {"20x15_m500_noise", 20, 15, 500, 0.0, 1e-3, PoseHandling::kSchur, 20},
      {"20x15_m500_outliers", 20, 15, 500, 0.1, 1e-3, PoseHandling::kSchur, 20},
      {"20x15_m500_outliers_joint", 20, 15, 500, 0.1, 1e-3, PoseHandling::kJoint, 20},
      {"20x15_m500_outliers_l2", 20, 15, 500, 0.1, 0.0, PoseHandling::kSchur, 20},
      {"20x15_m500_outliers_pcg10", 20, 15, 500, 0.1, 1e-3, PoseHandling::kSchur, 10},
      {"40x30_m2000_outliers", 40, 30, 2000, 0.1, 1e-3, PoseHandling::kSchur, 20},
      {"80x60_m8000_outliers", 80, 60, 8000, 0.1, 1e-3, PoseHandling::kSchur, 20},
  };
  int failures = 0;
  for (const Case& c : cases) {
    SyntheticRefineOptions so;
    so.nodes_x = c.nx;
    so.nodes_y = c.ny;
    so.num_matches = c.matches;
    so.outlier_fraction = c.outliers;
    so.huber_delta = c.huber;
    const SyntheticRefine s = MakeSyntheticRefine(so);
    const auto layout = backends::BuildRefineLayout(s.problem);
    GnOptions o;
    o.pose_handling = c.ph;
    o.pcg_iterations = c.pcg;
    RefineState cpu = s.initial;
    SolveSummary scpu;
    std::vector<double> cpu_ms;
    for (int r = 0; r < 3; ++r) {
      cpu = s.initial;
      scpu = SolveSummary{};
      const auto t0 = std::chrono::steady_clock::now();
      backends::cpu::SolveRefineWith(Serial{}, 1, s.problem, layout, o, &cpu, &scpu);
      cpu_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    }
    for (bool smem : {true, false}) {
    RefineState gpu = s.initial;
    SolveSummary sgpu;
    std::vector<double> e2e, kern;
    cudaError_t err = cudaSuccess;
    for (int r = 0; r < 25 && err == cudaSuccess; ++r) {
      gpu = s.initial;
      sgpu = SolveSummary{};
      float kms = 0;
      const auto t0 = std::chrono::steady_clock::now();
      err = backends::cuda::refine_detail::RunRefineSolve(stream, s.problem, layout, o, &gpu, &sgpu, &kms, smem);
      const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
      if (r >= 5) {
        e2e.push_back(ms);
        kern.push_back(kms);
      }
    }
    if (err != cudaSuccess) {
      std::printf("%s: CUDA error %s\n", c.name, cudaGetErrorString(err));
      ++failures;
      continue;
    }
    const RefineErrors pose = CompareRefine(cpu, gpu);
    double dmax = 0;
    for (std::size_t i = 0; i < cpu.d.size(); ++i)
      dmax = std::max({dmax, std::abs(double(cpu.d[i].x) - gpu.d[i].x), std::abs(double(cpu.d[i].y) - gpu.d[i].y),
                       std::abs(double(cpu.d[i].z) - gpu.d[i].z)});
    const double gcost = EvaluateCost(s.problem, gpu), ccost = EvaluateCost(s.problem, cpu);
    const double rel = std::abs(gcost - ccost) / ccost;
    const RefineErrors gt = CompareRefine(gpu, s.truth);
    const bool ok = rel <= 0.01 && pose.rotation_deg <= 0.05 && pose.translation <= 5e-5 && gcost <= sgpu.initial_cost &&
                    std::abs(gcost - sgpu.final_cost) <= 1e-9 * gcost;
    failures += ok ? 0 : 1;
    const int it = std::max(1, sgpu.iterations);
    std::printf(
        "%s %s%s: nodes %d matches %d | cpu cost %.9g -> %.9g (%d it, %d pcg, %s) | cuda cost %.9g -> %.9g (%d it, %d pcg, %s)"
        " | rel cost diff %.2e, pose diff %.2e deg %.2e mm, max |d diff| %.2e mm | gt err %.3f deg %.3f mm d %.3f mm"
        " | cpu(1 thread, serial) %.3f ms | cuda end-to-end median %.3f ms (min %.3f), kernel %.3f ms, %.1f us/iteration,"
        " %.2f us/pcg iteration\n",
        ok ? "PASS" : "FAIL", c.name, smem ? "" : " (global vectors)", s.problem.num_nodes, c.matches, scpu.initial_cost, scpu.final_cost, scpu.iterations,
        scpu.pcg_iterations_total, scpu.termination.c_str(), sgpu.initial_cost, sgpu.final_cost, sgpu.iterations,
        sgpu.pcg_iterations_total, sgpu.termination.c_str(), rel, pose.rotation_deg, pose.translation * 1e3, dmax * 1e3,
        gt.rotation_deg, gt.translation * 1e3, gt.displacement_rms * 1e3, Median(cpu_ms), Median(e2e),
        *std::min_element(e2e.begin(), e2e.end()), Median(kern), 1e3 * Median(kern) / it,
        1e3 * Median(kern) / std::max(1, sgpu.pcg_iterations_total));
    }
  }
  // Iteration-count sweep for the per-iteration cost (fixed work: no early stop).
  {
    const SyntheticRefine s = MakeSyntheticRefine();
    const auto layout = backends::BuildRefineLayout(s.problem);
    for (int pcg : {1, 10, 20, 40}) {
      GnOptions o;
      o.pcg_iterations = pcg;
      o.pcg_tolerance = 1e-30;
      o.function_tolerance = 0;
      std::vector<double> kern;
      SolveSummary sg;
      for (int r = 0; r < 15; ++r) {
        RefineState g = s.initial;
        sg = SolveSummary{};
        float kms = 0;
        backends::cuda::refine_detail::RunRefineSolve(stream, s.problem, layout, o, &g, &sg, &kms);
        if (r >= 3) kern.push_back(kms);
      }
      std::printf("sweep pcg_iterations %d: %d it, %d pcg total, kernel %.3f ms\n", pcg, sg.iterations,
                  sg.pcg_iterations_total, Median(kern));
    }
  }
  std::printf("failures: %d\n", failures);
  return failures == 0 ? 0 : 1;
}
