// Internal: option validation helpers that name the struct, field, value and constraint.
#pragma once

#include <cmath>
#include <sstream>
#include <string>

#include "nrslam/core/status.hpp"

namespace nrslam::detail {

template <typename T>
std::string FieldMessage(const char* owner, const char* field, const T& value, const char* rule) {
  std::ostringstream os;
  os << owner << "." << field << " = " << value << ": must be " << rule;
  return os.str();
}

}  // namespace nrslam::detail

#define NRSLAM_CHECK_OPTION(owner, field, cond, rule)                                      \
  do {                                                                                     \
    if (!(cond))                                                                           \
      return ::nrslam::InvalidArgument(::nrslam::detail::FieldMessage(owner, #field, field, rule)); \
  } while (0)

#define NRSLAM_OPTION_GT(owner, field, v) NRSLAM_CHECK_OPTION(owner, field, (field) > (v), "> " #v)
#define NRSLAM_OPTION_GE(owner, field, v) NRSLAM_CHECK_OPTION(owner, field, (field) >= (v), ">= " #v)
#define NRSLAM_OPTION_LT(owner, field, v) NRSLAM_CHECK_OPTION(owner, field, (field) < (v), "< " #v)
#define NRSLAM_OPTION_LE(owner, field, v) NRSLAM_CHECK_OPTION(owner, field, (field) <= (v), "<= " #v)
#define NRSLAM_OPTION_FINITE(owner, field) \
  NRSLAM_CHECK_OPTION(owner, field, std::isfinite(static_cast<double>(field)), "finite")
