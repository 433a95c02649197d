// nrslam: version and build information.
#pragma once

#include <string>

#include "nrslam/config.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

inline constexpr const char* kVersion = NRSLAM_VERSION_STRING;
// The version of the linked library (may differ from kVersion if headers and library mismatch).
NRSLAM_EXPORT const char* LibraryVersion();
// One line: version, compiled backends, CUDA architectures.
NRSLAM_EXPORT std::string BuildSummary();

}  // namespace nrslam
