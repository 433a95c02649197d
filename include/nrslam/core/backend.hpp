// nrslam: run-time backend selection and the execution Context.
//
// A Context decides where work runs: on the CPU (TBB, a configurable number of threads) or on a
// CUDA device. It is chosen at run time with this precedence:
//   1. ContextOptions::backend when set (an explicit argument),
//   2. the environment variable NRSLAM_BACKEND (auto | cpu | cuda),
//   3. auto: CUDA when this build has it and a device is visible, otherwise the CPU.
// An explicit (or environment) `cuda` that cannot be met is an kUnavailable error that says why
// ("built without CUDA" / "no CUDA device visible"); it never falls back to the CPU silently.
// The CPU thread count comes from ContextOptions::num_threads, else NRSLAM_NUM_THREADS, else all
// cores. Context is a cheap, copyable handle; copies share the same thread arena and CUDA stream.
#pragma once

#include <cstddef>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

enum class BackendKind { kAuto, kCpu, kCuda };

NRSLAM_EXPORT std::string_view ToString(BackendKind kind);  // "auto", "cpu", "cuda"
// Accepts "auto", "cpu", "cuda" (any case); anything else is kInvalidArgument naming the value.
NRSLAM_EXPORT Expected<BackendKind> ParseBackendKind(std::string_view text);

// True when this build of nrslam contains the CUDA backend.
NRSLAM_EXPORT bool IsCudaCompiled();

struct CudaDeviceInfo {
  int id = 0;
  std::string name;
  std::size_t total_memory_bytes = 0;
  int compute_major = 0;
  int compute_minor = 0;
  int multiprocessors = 0;
};

// Visible CUDA devices; never throws and never aborts. Empty in a build without CUDA, on a
// machine without a driver or without a device; `why_none` then receives the reason.
NRSLAM_EXPORT std::vector<CudaDeviceInfo> ListCudaDevices(std::string* why_none = nullptr);

// Resolves a request (unset = consult NRSLAM_BACKEND, then auto) to kCpu or kCuda, or an error.
NRSLAM_EXPORT Expected<BackendKind> ResolveBackend(std::optional<BackendKind> requested);

// Number of CPU threads a Context would use for `requested` (0 = NRSLAM_NUM_THREADS, then all
// cores). A bad NRSLAM_NUM_THREADS is an error naming the variable.
NRSLAM_EXPORT Expected<int> ResolveNumThreads(int requested);

// MiB kept by the CUDA device pool for `requested` (ContextOptions::cuda_pool_keep_mb; -1 =
// NRSLAM_CUDA_POOL_KEEP_MB, then 256). A bad NRSLAM_CUDA_POOL_KEEP_MB is an error naming it.
NRSLAM_EXPORT Expected<int> ResolveCudaPoolKeepMb(int requested);

struct ContextOptions {
  // Unset: the environment variable NRSLAM_BACKEND, then auto.
  std::optional<BackendKind> backend;
  // CPU worker threads; 0 = NRSLAM_NUM_THREADS when set, else every core. Must be >= 0.
  int num_threads = 0;
  // CUDA device ordinal used when the backend is CUDA. Must be >= 0.
  int cuda_device = 0;
  // MiB of unused device memory that nrslam's own stream-ordered pool keeps mapped between calls
  // (CUDA backend). The runtime's default pool hands unused memory back at every synchronisation,
  // so each frame's temporary buffers were mapped afresh; nrslam's pool keeps up to this much.
  // -1 = the environment variable NRSLAM_CUDA_POOL_KEEP_MB when set, else 256. 0 = use the
  // runtime's default pool (nrslam then changes nothing of the process's CUDA state). One pool per
  // device, shared by every Context of that device: the last Context created sets its size.
  int cuda_pool_keep_mb = -1;

  Status Validate() const;
};

class NRSLAM_EXPORT Context {
 public:
  class Impl;

  // An empty handle; every library call rejects it. Use Create() or Cpu().
  Context() = default;
  bool valid() const { return impl_ != nullptr; }

  static Expected<Context> Create(const ContextOptions& options = {});
  // A CPU context with `num_threads` threads (0 = default rules); never fails.
  static Context Cpu(int num_threads = 0);

  // The backend that actually runs: kCpu or kCuda, never kAuto.
  BackendKind backend() const;
  // What was asked for, after the precedence rules (kAuto when nothing was set).
  BackendKind backend_requested() const;
  bool is_cuda() const { return backend() == BackendKind::kCuda; }
  int num_threads() const;
  int cuda_device() const;
  // "cpu (2 threads)" or the CUDA device name.
  std::string device_name() const;
  // Waits for all queued device work; reports a pending CUDA error.
  Status Synchronize() const;

  const Impl& impl() const { return *impl_; }

 private:
  explicit Context(std::shared_ptr<Impl> impl) : impl_(std::move(impl)) {}
  std::shared_ptr<Impl> impl_;
};

}  // namespace nrslam
