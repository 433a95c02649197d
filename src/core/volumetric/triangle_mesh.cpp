#include "nrslam/core/triangle_mesh.hpp"

#include <cmath>
#include <string>

#include "nrslam/io/ply.hpp"

namespace nrslam {

Status TriangleMesh::Validate(std::string_view what) const {
  const std::string w(what);
  const std::size_t n = positions.size();
  if (!normals.empty() && normals.size() != n)
    return InvalidArgument(w + ": " + std::to_string(normals.size()) + " normals for " + std::to_string(n) + " vertices");
  if (!colors.empty() && colors.size() != n)
    return InvalidArgument(w + ": " + std::to_string(colors.size()) + " colours for " + std::to_string(n) + " vertices");
  for (const auto& [name, v] : scalars)
    if (v.size() != n)
      return InvalidArgument(w + ": attribute '" + name + "' has " + std::to_string(v.size()) + " values for " +
                             std::to_string(n) + " vertices");
  for (std::size_t i = 0; i < n; ++i) {
    if (!positions[i].allFinite()) return InvalidArgument(w + ": vertex " + std::to_string(i) + " is not finite");
    if (!normals.empty() && !(std::abs(normals[i].norm() - 1.0f) < 1e-3f))
      return InvalidArgument(w + ": normal " + std::to_string(i) + " is not unit");
  }
  for (std::size_t t = 0; t < triangles.size(); ++t)
    for (int k = 0; k < 3; ++k)
      if (triangles[t][k] < 0 || static_cast<std::size_t>(triangles[t][k]) >= n)
        return InvalidArgument(w + ": triangle " + std::to_string(t) + " indexes vertex " +
                               std::to_string(triangles[t][k]) + " of " + std::to_string(n));
  return Status::Ok();
}

PointCloud TriangleMesh::Vertices() const {
  PointCloud c;
  c.positions = positions;
  c.normals = normals;
  c.colors = colors;
  c.scalars = scalars;
  return c;
}

namespace io {

Status WriteMeshPly(const std::string& path, const TriangleMesh& mesh, const PlyWriteOptions& options) {
  Status s = mesh.Validate();
  if (!s.ok()) return s.Prepend("WriteMeshPly(" + path + ")");
  return WritePly(path, mesh.Vertices(), options, mesh.triangles);
}

}  // namespace io
}  // namespace nrslam
