// nrslam: a host point set with optional normals, colours and named scalar channels.
#pragma once

#include <Eigen/Core>
#include <map>
#include <string>
#include <vector>

#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

struct NRSLAM_EXPORT PointCloud {
  std::vector<Eigen::Vector3f> positions;  // metres
  std::vector<Eigen::Vector3f> normals;    // unit, empty or one per point
  std::vector<Rgb8> colors;                // empty or one per point
  std::map<std::string, std::vector<float>> scalars;  // e.g. "temperature"; one value per point

  std::size_t size() const { return positions.size(); }
  bool empty() const { return positions.empty(); }
  bool has_normals() const { return !normals.empty(); }
  bool has_colors() const { return !colors.empty(); }

  // Channel sizes agree; positions (and normals) finite; normals unit within 1e-3.
  Status Validate(std::string_view what = "PointCloud") const;
};

}  // namespace nrslam
