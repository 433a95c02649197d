// TUM trajectory files.
#include "nrslam/io/trajectory.hpp"

#include <cmath>
#include <fstream>

#include "io/text_util.hpp"

namespace nrslam::io {

Status WriteTumTrajectory(const std::string& path, const std::vector<TimedPose>& poses) {
  const std::string where = "WriteTumTrajectory(" + path + ")";
  for (std::size_t i = 0; i < poses.size(); ++i) {
    const auto& p = poses[i];
    const auto& q = p.T_world_camera.rotation();
    if (!std::isfinite(p.timestamp) || !p.T_world_camera.translation().allFinite() || !q.coeffs().allFinite())
      return InvalidArgument(where + ": pose " + std::to_string(i) + " has non-finite values");
  }
  std::ofstream out(path, std::ios::trunc);
  if (!out) return IoError(where + ": cannot open the file for writing");
  out << "# timestamp tx ty tz qx qy qz qw  (T_world_camera, seconds, metres)\n";
  for (const auto& p : poses) {
    const auto& t = p.T_world_camera.translation();
    const auto& q = p.T_world_camera.rotation();
    out << ShortestDouble(p.timestamp) << ' ' << ShortestDouble(t.x()) << ' ' << ShortestDouble(t.y()) << ' '
        << ShortestDouble(t.z()) << ' ' << ShortestDouble(q.x()) << ' ' << ShortestDouble(q.y()) << ' '
        << ShortestDouble(q.z()) << ' ' << ShortestDouble(q.w()) << '\n';
  }
  out.flush();
  if (!out) return IoError(where + ": write failed");
  return Status::Ok();
}

Expected<std::vector<TimedPose>> ReadTumTrajectory(const std::string& path) {
  const std::string where = "ReadTumTrajectory(" + path + ")";
  std::ifstream in(path);
  if (!in) return NotFound(where + ": cannot open the file");
  std::vector<TimedPose> poses;
  std::string line;
  int line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    const auto tok = SplitWhitespace(line);
    if (tok.empty() || tok[0][0] == '#') continue;
    const std::string at = where + ": line " + std::to_string(line_no) + ": ";
    if (tok.size() != 8)
      return IoError(at + "expected 8 fields 't tx ty tz qx qy qz qw', found " + std::to_string(tok.size()));
    double v[8];
    for (int k = 0; k < 8; ++k) {
      auto d = ParseDouble(tok[k]);
      if (!d || !std::isfinite(*d)) return IoError(at + "field " + std::to_string(k + 1) + " '" + tok[k] + "' is not a finite number");
      v[k] = *d;
    }
    const Eigen::Quaterniond q(v[7], v[4], v[5], v[6]);
    if (std::abs(q.norm() - 1.0) > 1e-3)
      return IoError(at + "quaternion norm " + std::to_string(q.norm()) + " is not 1 (tolerance 1e-3)");
    poses.push_back({v[0], SE3(q, Eigen::Vector3d(v[1], v[2], v[3]))});
  }
  if (in.bad()) return IoError(where + ": read failed");
  return poses;
}

}  // namespace nrslam::io
