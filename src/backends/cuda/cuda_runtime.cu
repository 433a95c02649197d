// CUDA backend: device discovery, streams and memory. Never aborts: every failure is a Status.
#include <cuda_runtime.h>

#include <array>
#include <atomic>
#include <cstdint>
#include <mutex>
#include <string>

#include "backends/backend_ops.hpp"
#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/device_pool.cuh"

namespace nrslam::backends::cuda {

std::vector<CudaDeviceInfo> Devices(std::string* why_none) {
  std::vector<CudaDeviceInfo> out;
  int n = 0;
  const cudaError_t e = cudaGetDeviceCount(&n);
  if (e != cudaSuccess) {
    cudaGetLastError();  // clear the sticky-free error state
    if (why_none) {
      if (e == cudaErrorNoDevice)
        *why_none = "no CUDA device visible";
      else if (e == cudaErrorInsufficientDriver)
        *why_none = "no CUDA device visible (no usable NVIDIA driver: cudaErrorInsufficientDriver)";
      else
        *why_none = std::string("no CUDA device visible (") + cudaGetErrorName(e) + ": " + cudaGetErrorString(e) + ")";
    }
    return out;
  }
  if (n == 0) {
    if (why_none) *why_none = "no CUDA device visible";
    return out;
  }
  for (int i = 0; i < n; ++i) {
    cudaDeviceProp p{};
    if (cudaGetDeviceProperties(&p, i) != cudaSuccess) continue;
    CudaDeviceInfo d;
    d.id = i;
    d.name = p.name;
    d.total_memory_bytes = p.totalGlobalMem;
    d.compute_major = p.major;
    d.compute_minor = p.minor;
    d.multiprocessors = p.multiProcessorCount;
    out.push_back(d);
  }
  if (out.empty() && why_none) *why_none = "no CUDA device visible (device properties unreadable)";
  return out;
}

int DeviceCount(std::string* why_none) { return static_cast<int>(Devices(why_none).size()); }

namespace {
constexpr int kMaxPoolDevices = 64;
// The pool of each device ordinal (nullptr: the runtime's default pool). Written under the mutex,
// read without it on every allocation.
std::array<std::atomic<cudaMemPool_t>, kMaxPoolDevices> g_pools{};
std::array<cudaMemPool_t, kMaxPoolDevices> g_created{};  // kept for reuse after a switch to 0
std::mutex g_pool_mutex;
}  // namespace

Status ConfigureDevicePool(int device, std::size_t keep_bytes) {
  if (device < 0 || device >= kMaxPoolDevices)
    return InvalidArgument("CUDA device " + std::to_string(device) + ": nrslam's device pool supports ordinals 0.." +
                           std::to_string(kMaxPoolDevices - 1));
  std::lock_guard<std::mutex> lock(g_pool_mutex);
  if (keep_bytes == 0) {
    g_pools[device].store(nullptr, std::memory_order_release);
    return Status::Ok();
  }
  cudaMemPool_t pool = g_created[device];
  if (pool == nullptr) {
    cudaMemPoolProps props{};
    props.allocType = cudaMemAllocationTypePinned;
    props.handleTypes = cudaMemHandleTypeNone;
    props.location.type = cudaMemLocationTypeDevice;
    props.location.id = device;
    NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemPoolCreate(&pool, &props));
    g_created[device] = pool;
  }
  std::uint64_t threshold = keep_bytes;
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemPoolSetAttribute(pool, cudaMemPoolAttrReleaseThreshold, &threshold));
  g_pools[device].store(pool, std::memory_order_release);
  return Status::Ok();
}

cudaError_t PoolMallocAsync(void** ptr, std::size_t bytes, cudaStream_t stream) {
  int device = 0;
  const cudaError_t e = cudaGetDevice(&device);
  if (e != cudaSuccess) return e;
  cudaMemPool_t pool =
      device >= 0 && device < kMaxPoolDevices ? g_pools[device].load(std::memory_order_acquire) : nullptr;
  return pool != nullptr ? cudaMallocFromPoolAsync(ptr, bytes, pool, stream) : cudaMallocAsync(ptr, bytes, stream);
}

Status CreateStream(int device, void** stream) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(device));
  cudaStream_t s = nullptr;
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamCreateWithFlags(&s, cudaStreamNonBlocking));
  *stream = s;
  return Status::Ok();
}

void DestroyStream(int device, void* stream) noexcept {
  if (cudaSetDevice(device) == cudaSuccess) cudaStreamDestroy(static_cast<cudaStream_t>(stream));
}

Status Synchronize(int device, void* stream) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(device));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(static_cast<cudaStream_t>(stream)));
  return Status::Ok();
}

Status Allocate(int device, std::size_t bytes, void** ptr) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(device));
  const cudaError_t e = cudaMalloc(ptr, bytes);
  if (e != cudaSuccess) {
    cudaGetLastError();
    return CudaStatus(e, ("cudaMalloc(" + std::to_string(bytes) + " bytes)").c_str(), __FILE__, __LINE__);
  }
  return Status::Ok();
}

void Free(int device, void* ptr) noexcept {
  if (cudaSetDevice(device) == cudaSuccess) cudaFree(ptr);
}

Status AllocatePinned(std::size_t bytes, void** ptr) {
  const cudaError_t e = cudaMallocHost(ptr, bytes);
  if (e != cudaSuccess) {
    cudaGetLastError();
    *ptr = nullptr;
    return CudaStatus(e, ("cudaMallocHost(" + std::to_string(bytes) + " bytes)").c_str(), __FILE__, __LINE__);
  }
  return Status::Ok();
}

void FreePinned(void* ptr) noexcept {
  if (ptr && cudaFreeHost(ptr) != cudaSuccess) cudaGetLastError();
}

Status CopyHostToDevice(int device, void* stream, void* dst, const void* src, std::size_t bytes) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(device));
  auto s = static_cast<cudaStream_t>(stream);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyHostToDevice, s));
  // The source is pageable host memory the caller may free right after: finish before returning.
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(s));
  return Status::Ok();
}

Status CopyDeviceToHost(int device, void* stream, void* dst, const void* src, std::size_t bytes) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(device));
  auto s = static_cast<cudaStream_t>(stream);
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyDeviceToHost, s));
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaStreamSynchronize(s));
  return Status::Ok();
}

Status CopyDeviceToDevice(int device, void* stream, void* dst, const void* src, std::size_t bytes) {
  NRSLAM_CUDA_RETURN_IF_ERROR(cudaSetDevice(device));
  NRSLAM_CUDA_RETURN_IF_ERROR(
      cudaMemcpyAsync(dst, src, bytes, cudaMemcpyDeviceToDevice, static_cast<cudaStream_t>(stream)));
  return Status::Ok();
}

}  // namespace nrslam::backends::cuda
