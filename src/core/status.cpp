#include "nrslam/core/status.hpp"

namespace nrslam {

std::string_view ToString(StatusCode code) {
  switch (code) {
    case StatusCode::kOk: return "ok";
    case StatusCode::kInvalidArgument: return "invalid_argument";
    case StatusCode::kOutOfRange: return "out_of_range";
    case StatusCode::kUnavailable: return "unavailable";
    case StatusCode::kNotFound: return "not_found";
    case StatusCode::kIoError: return "io_error";
    case StatusCode::kOutOfMemory: return "out_of_memory";
    case StatusCode::kNotConverged: return "not_converged";
    case StatusCode::kFailedPrecondition: return "failed_precondition";
    case StatusCode::kCudaError: return "cuda_error";
    case StatusCode::kInternal: return "internal";
  }
  return "unknown";
}

std::string Status::ToString() const {
  if (ok()) return "ok";
  return std::string(nrslam::ToString(code_)) + ": " + message_;
}

Status& Status::Prepend(std::string_view context) {
  if (!ok()) message_ = std::string(context) + ": " + message_;
  return *this;
}

Error::Error(Status status) : status_(std::move(status)), what_(status_.ToString()) {}

}  // namespace nrslam
