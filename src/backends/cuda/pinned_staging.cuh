// Internal (CUDA only): page-locked host staging buffers for the one-upload / one-download calls
// (EMDQ, the refinement solve). A copy between the device and pageable host memory is staged by
// the driver through its own page-locked buffer, synchronously; from page-locked memory it is one
// DMA. One buffer per direction and host thread, grown on demand (power of two, at least 64 KiB)
// and kept until the thread ends. A caller must finish with a buffer (synchronise its stream)
// before the thread's next call of Get() for the same direction, which may free it to grow.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>

namespace nrslam::backends::cuda {

class PinnedStage {
 public:
  PinnedStage() = default;
  PinnedStage(const PinnedStage&) = delete;
  PinnedStage& operator=(const PinnedStage&) = delete;
  ~PinnedStage() {
    if (p_ != nullptr) cudaFreeHost(p_);  // an error at process exit (runtime unloading) is harmless
  }
  // A page-locked buffer of at least `bytes`, or nullptr when none can be had (the caller then
  // stages in pageable memory).
  unsigned char* Get(std::size_t bytes) {
    if (bytes <= cap_) return static_cast<unsigned char*>(p_);
    if (p_ != nullptr) cudaFreeHost(p_);
    p_ = nullptr;
    cap_ = 0;
    std::size_t c = 64 << 10;
    while (c < bytes) c <<= 1;
    if (cudaMallocHost(&p_, c) != cudaSuccess) {
      cudaGetLastError();  // clear the sticky-free error state of the failed allocation
      p_ = nullptr;
      return nullptr;
    }
    cap_ = c;
    return static_cast<unsigned char*>(p_);
  }

 private:
  void* p_ = nullptr;
  std::size_t cap_ = 0;
};

inline PinnedStage& PinnedUploadStage() {
  thread_local PinnedStage s;
  return s;
}
inline PinnedStage& PinnedDownloadStage() {
  thread_local PinnedStage s;
  return s;
}

}  // namespace nrslam::backends::cuda
