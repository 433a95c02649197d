#include "nrslam/sim/common.hpp"

#include <string>

namespace nrslam::sim {

std::string_view ToString(Trajectory t) {
  switch (t) {
    case Trajectory::kScan: return "scan";
    case Trajectory::kHover: return "hover";
    case Trajectory::kOrbit: return "orbit";
  }
  return "unknown";
}

Expected<Trajectory> ParseTrajectory(std::string_view text) {
  if (text == "scan") return Trajectory::kScan;
  if (text == "hover") return Trajectory::kHover;
  if (text == "orbit") return Trajectory::kOrbit;
  return InvalidArgument("unknown trajectory '" + std::string(text) + "' (expected scan, hover or orbit)");
}

}  // namespace nrslam::sim
