// Internal: diagnostic switches read from the environment (NRSLAM_*_PROFILE and the like).
#pragma once

#include <cstdlib>

namespace nrslam::detail {

// True when the variable is set, non-empty and does not start with '0'.
inline bool EnvFlag(const char* name) {
  const char* v = std::getenv(name);
  return v != nullptr && v[0] != '\0' && v[0] != '0';
}

}  // namespace nrslam::detail
