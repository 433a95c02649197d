// nrslam: PLY point clouds and meshes (binary little-endian or ASCII), readable by MeshLab and
// Open3D. Vertices carry x y z (float), optional nx ny nz, red green blue (uchar) and any named
// float scalar (e.g. "temperature"); optional triangle faces ("vertex_indices", int32).
#pragma once

#include <array>
#include <string>
#include <vector>

#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/triangle_mesh.hpp"
#include "nrslam/export.hpp"

namespace nrslam::io {

using Triangle = std::array<int, 3>;

struct PlyWriteOptions {
  bool binary = true;        // binary_little_endian 1.0; false = ascii 1.0
  std::string comment;       // optional "comment" line in the header
};

// Validates the cloud (and that faces index existing vertices) before writing anything.
NRSLAM_EXPORT Status WritePly(const std::string& path, const PointCloud& cloud, const PlyWriteOptions& options = {},
                              const std::vector<Triangle>& faces = {});

// Reads what WritePly writes, and PLY files from other tools with float/double coordinates,
// uchar colours, float/double scalars and triangle (or polygon, fan-split) faces.
NRSLAM_EXPORT Expected<PointCloud> ReadPly(const std::string& path, std::vector<Triangle>* faces = nullptr);

// Writes a triangle mesh: its vertices with normals, colours and every named scalar attribute as a
// float vertex property (marching-cubes meshes of a TsdfVolume carry `temperature`), then its faces.
// The mesh is validated before anything is written.
NRSLAM_EXPORT Status WriteMeshPly(const std::string& path, const TriangleMesh& mesh,
                                  const PlyWriteOptions& options = {});

}  // namespace nrslam::io
