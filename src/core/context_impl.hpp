// Internal: what a Context holds. Not installed.
#pragma once

#include <tbb/task_arena.h>

#include <memory>
#include <string>

#include "nrslam/core/backend.hpp"

namespace nrslam {

class Context::Impl {
 public:
  BackendKind backend = BackendKind::kCpu;
  BackendKind requested = BackendKind::kAuto;
  int num_threads = 1;
  int cuda_device = 0;
  std::string device_name;
  // CPU work runs inside this arena so that num_threads is honoured.
  std::unique_ptr<tbb::task_arena> arena;
  // cudaStream_t of this context (CUDA backend only); all device work is queued on it.
  void* stream = nullptr;

  ~Impl();

  template <typename F>
  void Run(F&& f) const {
    arena->execute(std::forward<F>(f));
  }
};

}  // namespace nrslam
