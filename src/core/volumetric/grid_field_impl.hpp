// Internal: what a GridDeformationField holds (shared with the non-rigid solver).
#pragma once

#include <cstdint>
#include <vector>

#include "kernels/nonrigid_kernels.hpp"
#include "nrslam/volumetric/grid_deformation_field.hpp"

namespace nrslam {

class GridDeformationField::Impl {
 public:
  Context ctx;
  GridDeformationFieldOptions options;
  int nx = 0, ny = 0, nz = 0;
  std::vector<std::int32_t> index;       // lattice -> node, -1 inactive (host)
  std::vector<Float3> rest, pos;
  std::vector<Quat4> rot;
  std::vector<Eigen::Vector3i> coords;
  // Backend copies (CUDA only; the CPU backend reads the host vectors).
  Buffer<std::int32_t> d_index;
  Buffer<Float3> d_rest, d_pos;
  Buffer<Quat4> d_rot;
  SE3 global;
  mutable GridApplyStats stats;
  std::uint64_t topology_version = 0;    // bumped when nodes are added

  std::int64_t Linear(int x, int y, int z) const { return (static_cast<std::int64_t>(z) * ny + y) * nx + x; }
  Float3 RestOf(int x, int y, int z) const {
    const auto& o = options.bounds_min;
    const double s = options.spacing;
    return {static_cast<float>(o.x() + x * s), static_cast<float>(o.y() + y * s), static_cast<float>(o.z() + z * s)};
  }
  // View of the field on its backend (host pointers on the CPU).
  kernels::GridView View() const;
  kernels::GridView HostView() const;
  Status UploadAll();    // index + nodes (CUDA)
  Status UploadState();  // positions + rotations (CUDA)
};

}  // namespace nrslam
