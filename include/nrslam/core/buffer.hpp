// nrslam: Buffer<T>, an owning array in the memory of a Context's backend.
//
// On the CPU backend the memory is host memory (64-byte aligned); on the CUDA backend it is
// device memory, and data moves only through the explicit Upload/Download/ToHost calls. Buffers
// are move-only; capacity grows and never shrinks, so Resize in a per-frame loop does not
// reallocate once the largest size has been seen.
#pragma once

#include <cstddef>
#include <span>
#include <type_traits>
#include <utility>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

enum class MemoryKind { kHost, kCuda };

namespace detail {
NRSLAM_EXPORT Expected<void*> Allocate(const Context& ctx, std::size_t bytes);
NRSLAM_EXPORT void Free(const Context& ctx, void* ptr) noexcept;
// Copies between host memory and the context's memory. `to_backend` = host -> context memory.
NRSLAM_EXPORT Status CopyToBackend(const Context& ctx, void* dst, const void* src, std::size_t bytes);
NRSLAM_EXPORT Status CopyFromBackend(const Context& ctx, void* dst, const void* src, std::size_t bytes);
NRSLAM_EXPORT Status CopyWithinBackend(const Context& ctx, void* dst, const void* src, std::size_t bytes);
}  // namespace detail

template <typename T>
class Buffer {
  static_assert(std::is_trivially_copyable_v<T>, "Buffer<T> needs a trivially copyable T");

 public:
  Buffer() = default;
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;
  Buffer(Buffer&& o) noexcept { swap(o); }
  Buffer& operator=(Buffer&& o) noexcept {
    if (this != &o) {
      Release();
      swap(o);
    }
    return *this;
  }
  ~Buffer() { Release(); }

  // An uninitialised buffer of n elements in ctx's memory.
  static Expected<Buffer> Create(const Context& ctx, std::size_t n) {
    Buffer b;
    b.ctx_ = ctx;
    b.has_ctx_ = true;
    Status s = b.Resize(n);
    if (!s.ok()) return s;
    return b;
  }
  static Expected<Buffer> FromHost(const Context& ctx, std::span<const T> host) {
    auto b = Create(ctx, host.size());
    if (!b.ok()) return b.status();
    Status s = detail::CopyToBackend(ctx, b->data_, host.data(), host.size_bytes());
    if (!s.ok()) return s;
    return std::move(b).value();
  }

  // Changes the size; keeps the first min(old, n) elements; capacity only grows.
  Status Resize(std::size_t n) {
    if (!has_ctx_) return FailedPrecondition("Buffer::Resize on a buffer with no context");
    if (n > capacity_) {
      auto p = detail::Allocate(ctx_, n * sizeof(T));
      if (!p.ok()) return p.status();
      if (size_ > 0) {
        Status s = detail::CopyWithinBackend(ctx_, *p, data_, size_ * sizeof(T));
        if (!s.ok()) {
          detail::Free(ctx_, *p);
          return s;
        }
      }
      detail::Free(ctx_, data_);
      data_ = static_cast<T*>(*p);
      capacity_ = n;
    }
    size_ = n;
    return Status::Ok();
  }

  // Replaces the contents with `host` (resizing as needed).
  Status Upload(std::span<const T> host) {
    NRSLAM_RETURN_IF_ERROR(Resize(host.size()));
    return detail::CopyToBackend(ctx_, data_, host.data(), host.size_bytes());
  }
  // Copies the contents to `host`, which must have size() elements.
  Status Download(std::span<T> host) const {
    if (host.size() != size_)
      return InvalidArgument("Buffer::Download: destination has " + std::to_string(host.size()) +
                             " elements, buffer has " + std::to_string(size_));
    if (size_ == 0) return Status::Ok();
    return detail::CopyFromBackend(ctx_, host.data(), data_, size_ * sizeof(T));
  }
  Expected<std::vector<T>> ToHost() const {
    std::vector<T> v(size_);
    Status s = Download(v);
    if (!s.ok()) return s;
    return v;
  }

  T* data() { return data_; }
  const T* data() const { return data_; }
  std::size_t size() const { return size_; }
  std::size_t capacity() const { return capacity_; }
  std::size_t size_bytes() const { return size_ * sizeof(T); }
  bool empty() const { return size_ == 0; }
  MemoryKind memory() const {
    return has_ctx_ && ctx_.is_cuda() ? MemoryKind::kCuda : MemoryKind::kHost;
  }
  bool has_context() const { return has_ctx_; }
  const Context& context() const { return ctx_; }

 private:
  void Release() noexcept {
    if (data_ != nullptr) detail::Free(ctx_, data_);
    data_ = nullptr;
    size_ = capacity_ = 0;
  }
  void swap(Buffer& o) noexcept {
    std::swap(ctx_, o.ctx_);
    std::swap(has_ctx_, o.has_ctx_);
    std::swap(data_, o.data_);
    std::swap(size_, o.size_);
    std::swap(capacity_, o.capacity_);
  }

  Context ctx_;  // empty handle until Create()
  bool has_ctx_ = false;
  T* data_ = nullptr;
  std::size_t size_ = 0;
  std::size_t capacity_ = 0;
};

}  // namespace nrslam
