// nrslam: camera trajectories in the TUM format, one line per pose:
//   t tx ty tz qx qy qz qw        (T_world_camera: camera-to-world, metres, seconds)
// Lines starting with '#' are comments.
#pragma once

#include <string>
#include <vector>

#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam::io {

struct TimedPose {
  double timestamp = 0;  // seconds
  SE3 T_world_camera;
};

NRSLAM_EXPORT Status WriteTumTrajectory(const std::string& path, const std::vector<TimedPose>& poses);
// Errors name the file and line: wrong field count, non-numbers, non-unit quaternion (|q| off by >1e-3).
NRSLAM_EXPORT Expected<std::vector<TimedPose>> ReadTumTrajectory(const std::string& path);

}  // namespace nrslam::io
