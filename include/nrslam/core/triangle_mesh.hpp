// nrslam: a host triangle mesh with optional per-vertex normals, colours and named scalar
// attributes (e.g. "temperature"), as produced by marching cubes and written to PLY.
#pragma once

#include <Eigen/Core>
#include <array>
#include <map>
#include <string>
#include <string_view>
#include <vector>

#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

struct NRSLAM_EXPORT TriangleMesh {
  std::vector<Eigen::Vector3f> positions;             // metres
  std::vector<Eigen::Vector3f> normals;               // unit, empty or one per vertex
  std::vector<Rgb8> colors;                           // empty or one per vertex
  std::map<std::string, std::vector<float>> scalars;  // named per-vertex attributes, one value per vertex
  std::vector<std::array<int, 3>> triangles;          // vertex indices; counter-clockwise seen from the normal side

  std::size_t num_vertices() const { return positions.size(); }
  std::size_t num_triangles() const { return triangles.size(); }
  bool empty() const { return positions.empty(); }

  // Attribute sizes agree with the vertex count; positions and normals finite, normals unit
  // within 1e-3; triangle indices in range. `what` names the mesh in the message.
  Status Validate(std::string_view what = "TriangleMesh") const;
  // The vertices with their attributes (no triangles).
  PointCloud Vertices() const;
};

}  // namespace nrslam
