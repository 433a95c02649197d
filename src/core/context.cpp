#include <tbb/info.h>

#include <algorithm>
#include <cctype>
#include <charconv>
#include <cstdlib>
#include <cstring>
#include <string>

#include "backends/backend_ops.hpp"
#include "context_impl.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "validate.hpp"

namespace nrslam {

std::string_view ToString(BackendKind kind) {
  switch (kind) {
    case BackendKind::kAuto: return "auto";
    case BackendKind::kCpu: return "cpu";
    case BackendKind::kCuda: return "cuda";
  }
  return "unknown";
}

Expected<BackendKind> ParseBackendKind(std::string_view text) {
  std::string s(text);
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  if (s == "auto") return BackendKind::kAuto;
  if (s == "cpu") return BackendKind::kCpu;
  if (s == "cuda") return BackendKind::kCuda;
  return InvalidArgument("unknown backend '" + std::string(text) + "': expected auto, cpu or cuda");
}

bool IsCudaCompiled() { return NRSLAM_WITH_CUDA != 0; }

std::vector<CudaDeviceInfo> ListCudaDevices(std::string* why_none) {
#if NRSLAM_WITH_CUDA
  return backends::cuda::Devices(why_none);
#else
  if (why_none) *why_none = "built without CUDA";
  return {};
#endif
}

Expected<BackendKind> ResolveBackend(std::optional<BackendKind> requested) {
  BackendKind want = BackendKind::kAuto;
  std::string source = "requested";  // who asked, for the message
  if (requested) {
    want = *requested;
  } else if (const char* env = std::getenv("NRSLAM_BACKEND"); env != nullptr && *env != '\0') {
    auto parsed = ParseBackendKind(env);
    if (!parsed.ok()) return Status(parsed.status()).Prepend("environment variable NRSLAM_BACKEND");
    want = *parsed;
    source = "requested by NRSLAM_BACKEND";
  }
  if (want == BackendKind::kCpu) return BackendKind::kCpu;
  std::string why;
  const bool have_device = !ListCudaDevices(&why).empty();
  if (want == BackendKind::kAuto) return have_device ? BackendKind::kCuda : BackendKind::kCpu;
  if (!have_device)
    return Unavailable("backend cuda " + source + " but it cannot be used: " + why);
  return BackendKind::kCuda;
}

namespace {
// The integer value of environment variable `name` (>= min_value, which is >= 0), -1 when it is
// unset or empty, or an error naming the variable and what it must be.
Expected<int> EnvInt(const char* name, int min_value, const char* must_be) {
  const char* env = std::getenv(name);
  if (env == nullptr || *env == '\0') return -1;
  int v = 0;
  const char* end = env + std::char_traits<char>::length(env);
  auto [ptr, ec] = std::from_chars(env, end, v);
  if (ec != std::errc() || ptr != end || v < min_value)
    return InvalidArgument(std::string("environment variable ") + name + " = '" + env + "': must be " + must_be);
  return v;
}
}  // namespace

Expected<int> ResolveNumThreads(int requested) {
  if (requested < 0)
    return InvalidArgument("num_threads = " + std::to_string(requested) + ": must be >= 0");
  if (requested > 0) return requested;
  auto env = EnvInt("NRSLAM_NUM_THREADS", 1, "a positive integer");
  if (!env.ok() || *env >= 0) return env;
  return std::max(1, tbb::info::default_concurrency());
}

Expected<int> ResolveCudaPoolKeepMb(int requested) {
  if (requested < -1)
    return InvalidArgument("cuda_pool_keep_mb = " + std::to_string(requested) + ": must be >= -1");
  if (requested >= 0) return requested;
  auto env = EnvInt("NRSLAM_CUDA_POOL_KEEP_MB", 0, "a non-negative integer (MiB)");
  if (!env.ok() || *env >= 0) return env;
  return 256;
}

Status ContextOptions::Validate() const {
  NRSLAM_OPTION_GE("ContextOptions", num_threads, 0);
  NRSLAM_OPTION_GE("ContextOptions", cuda_device, 0);
  NRSLAM_OPTION_GE("ContextOptions", cuda_pool_keep_mb, -1);
  return Status::Ok();
}

Context::Impl::~Impl() {
#if NRSLAM_WITH_CUDA
  if (stream != nullptr) backends::cuda::DestroyStream(cuda_device, stream);
#endif
}

Expected<Context> Context::Create(const ContextOptions& options) {
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  auto kind = ResolveBackend(options.backend);
  if (!kind.ok()) return kind.status();
  auto threads = ResolveNumThreads(options.num_threads);
  if (!threads.ok()) return threads.status();

  auto impl = std::make_shared<Impl>();
  impl->requested = options.backend.value_or(BackendKind::kAuto);
  if (!options.backend) {
    if (const char* env = std::getenv("NRSLAM_BACKEND"); env && *env) impl->requested = *ParseBackendKind(env);
  }
  impl->backend = *kind;
  impl->num_threads = *threads;
  impl->arena = std::make_unique<tbb::task_arena>(impl->num_threads);
  impl->cuda_device = options.cuda_device;
  impl->device_name = "cpu (" + std::to_string(impl->num_threads) + " threads)";
#if NRSLAM_WITH_CUDA
  if (impl->backend == BackendKind::kCuda) {
    std::string why;
    auto devices = backends::cuda::Devices(&why);
    if (options.cuda_device >= static_cast<int>(devices.size()))
      return Unavailable("ContextOptions.cuda_device = " + std::to_string(options.cuda_device) + ": only " +
                         std::to_string(devices.size()) + " CUDA device(s) visible");
    impl->device_name = devices[options.cuda_device].name;
    auto pool_keep_mb = ResolveCudaPoolKeepMb(options.cuda_pool_keep_mb);
    if (!pool_keep_mb.ok()) return pool_keep_mb.status();
    NRSLAM_RETURN_IF_ERROR(backends::cuda::CreateStream(impl->cuda_device, &impl->stream));
    NRSLAM_RETURN_IF_ERROR(backends::cuda::ConfigureDevicePool(
        impl->cuda_device, static_cast<std::size_t>(*pool_keep_mb) << 20));
  }
#endif
  return Context(std::move(impl));
}

Context Context::Cpu(int num_threads) {
  ContextOptions o;
  o.backend = BackendKind::kCpu;
  o.num_threads = num_threads < 0 ? 0 : num_threads;
  auto c = Create(o);
  if (c.ok()) return *c;
  // A bad NRSLAM_NUM_THREADS: fall back to all cores rather than failing a CPU context.
  o.num_threads = std::max(1, tbb::info::default_concurrency());
  return *Create(o);
}

BackendKind Context::backend() const { return impl_ ? impl_->backend : BackendKind::kCpu; }
BackendKind Context::backend_requested() const { return impl_ ? impl_->requested : BackendKind::kAuto; }
int Context::num_threads() const { return impl_ ? impl_->num_threads : 0; }
int Context::cuda_device() const { return impl_ ? impl_->cuda_device : 0; }
std::string Context::device_name() const { return impl_ ? impl_->device_name : "none"; }

Status Context::Synchronize() const {
  if (!impl_) return FailedPrecondition("Context::Synchronize on an empty Context");
#if NRSLAM_WITH_CUDA
  if (impl_->backend == BackendKind::kCuda) return backends::cuda::Synchronize(impl_->cuda_device, impl_->stream);
#endif
  return Status::Ok();
}

// ---- Buffer memory ------------------------------------------------------------------------

namespace detail {

Expected<void*> Allocate(const Context& ctx, std::size_t bytes) {
  if (!ctx.valid()) return FailedPrecondition("allocation with an empty Context");
  if (bytes == 0) bytes = 1;
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) {
    void* p = nullptr;
    NRSLAM_RETURN_IF_ERROR(backends::cuda::Allocate(ctx.cuda_device(), bytes, &p));
    return p;
  }
#endif
  const std::size_t rounded = (bytes + 63) / 64 * 64;
  void* p = std::aligned_alloc(64, rounded);
  if (p == nullptr)
    return Status(StatusCode::kOutOfMemory, "host allocation of " + std::to_string(bytes) + " bytes failed");
  return p;
}

void Free(const Context& ctx, void* ptr) noexcept {
  if (ptr == nullptr) return;
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) {
    backends::cuda::Free(ctx.cuda_device(), ptr);
    return;
  }
#endif
  std::free(ptr);
}

Status CopyToBackend(const Context& ctx, void* dst, const void* src, std::size_t bytes) {
  if (bytes == 0) return Status::Ok();
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) return backends::cuda::CopyHostToDevice(ctx.cuda_device(), ctx.impl().stream, dst, src, bytes);
#endif
  std::memcpy(dst, src, bytes);
  return Status::Ok();
}

Status CopyFromBackend(const Context& ctx, void* dst, const void* src, std::size_t bytes) {
  if (bytes == 0) return Status::Ok();
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) return backends::cuda::CopyDeviceToHost(ctx.cuda_device(), ctx.impl().stream, dst, src, bytes);
#endif
  std::memcpy(dst, src, bytes);
  return Status::Ok();
}

Status CopyWithinBackend(const Context& ctx, void* dst, const void* src, std::size_t bytes) {
  if (bytes == 0) return Status::Ok();
#if NRSLAM_WITH_CUDA
  if (ctx.is_cuda()) return backends::cuda::CopyDeviceToDevice(ctx.cuda_device(), ctx.impl().stream, dst, src, bytes);
#endif
  std::memcpy(dst, src, bytes);
  return Status::Ok();
}

}  // namespace detail
}  // namespace nrslam
