// nrslam: status codes, Status, Expected<T> and the Error exception.
//
// Recoverable failures (bad input, unavailable backend, I/O problems) are reported as a Status or
// an Expected<T>; nothing in the library aborts on bad input. Expected<T>::value() throws
// nrslam::Error when it holds an error, so callers that prefer exceptions can use it that way.
#pragma once

#include <string>
#include <string_view>
#include <utility>
#include <variant>

#include "nrslam/export.hpp"

namespace nrslam {

enum class StatusCode {
  kOk = 0,
  kInvalidArgument,    // bad input value or options field
  kOutOfRange,         // an index or size outside what is allowed
  kUnavailable,        // a backend or device that cannot be used here
  kNotFound,           // a file or item that does not exist
  kIoError,            // a file that cannot be read or written, or is malformed
  kOutOfMemory,        // host or device allocation failed
  kNotConverged,       // an iterative method stopped without meeting its criterion
  kFailedPrecondition, // the object is not in a state that allows the call
  kCudaError,          // a CUDA runtime call failed
  kInternal,           // a bug in nrslam
};

NRSLAM_EXPORT std::string_view ToString(StatusCode code);

class NRSLAM_EXPORT Status {
 public:
  Status() = default;  // OK
  Status(StatusCode code, std::string message) : code_(code), message_(std::move(message)) {}

  static Status Ok() { return {}; }

  bool ok() const { return code_ == StatusCode::kOk; }
  StatusCode code() const { return code_; }
  const std::string& message() const { return message_; }
  // "invalid_argument: DeformationGraphOptions.node_spacing = -1 must be > 0"
  std::string ToString() const;

  // Prefixes the message with a context, e.g. the function or file that failed.
  Status& Prepend(std::string_view context);

 private:
  StatusCode code_ = StatusCode::kOk;
  std::string message_;
};

// Convenience constructors.
inline Status InvalidArgument(std::string m) { return {StatusCode::kInvalidArgument, std::move(m)}; }
inline Status OutOfRange(std::string m) { return {StatusCode::kOutOfRange, std::move(m)}; }
inline Status Unavailable(std::string m) { return {StatusCode::kUnavailable, std::move(m)}; }
inline Status NotFound(std::string m) { return {StatusCode::kNotFound, std::move(m)}; }
inline Status IoError(std::string m) { return {StatusCode::kIoError, std::move(m)}; }
inline Status FailedPrecondition(std::string m) { return {StatusCode::kFailedPrecondition, std::move(m)}; }
inline Status InternalError(std::string m) { return {StatusCode::kInternal, std::move(m)}; }

// Exception carrying a Status; thrown only by Expected<T>::value() and Status::ThrowIfError helpers.
class NRSLAM_EXPORT Error : public std::exception {
 public:
  explicit Error(Status status);
  const char* what() const noexcept override { return what_.c_str(); }
  const Status& status() const { return status_; }
  StatusCode code() const { return status_.code(); }

 private:
  Status status_;
  std::string what_;
};

inline void ThrowIfError(const Status& s) {
  if (!s.ok()) throw Error(s);
}

// A value or an error Status (a small stand-in for C++23 std::expected).
template <typename T>
class Expected {
 public:
  Expected(T value) : v_(std::move(value)) {}             // NOLINT: implicit on purpose
  Expected(Status status) : v_(std::move(status)) {       // NOLINT: implicit on purpose
    if (std::get<Status>(v_).ok())
      v_ = Status(StatusCode::kInternal, "Expected constructed from an OK status without a value");
  }

  bool ok() const { return std::holds_alternative<T>(v_); }
  explicit operator bool() const { return ok(); }

  // The error; an OK status when a value is held.
  Status status() const { return ok() ? Status() : std::get<Status>(v_); }

  T& value() & {
    if (!ok()) throw Error(std::get<Status>(v_));
    return std::get<T>(v_);
  }
  const T& value() const& {
    if (!ok()) throw Error(std::get<Status>(v_));
    return std::get<T>(v_);
  }
  T&& value() && {
    if (!ok()) throw Error(std::get<Status>(v_));
    return std::move(std::get<T>(v_));
  }
  T& operator*() & { return value(); }
  const T& operator*() const& { return value(); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }

 private:
  std::variant<T, Status> v_;
};

}  // namespace nrslam

// Propagates a non-OK Status out of the calling function.
#define NRSLAM_RETURN_IF_ERROR(expr)                    \
  do {                                                  \
    ::nrslam::Status nrslam_status_tmp_ = (expr);       \
    if (!nrslam_status_tmp_.ok()) return nrslam_status_tmp_; \
  } while (0)
