// nrslam: a non-rigid warp of space, canonical -> deformed (world frame, metres), evaluated in
// batches in the memory of its backend. The volumetric fusion integrates through it; the grid
// deformation field implements it.
#pragma once

#include "nrslam/core/buffer.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

class NRSLAM_EXPORT SpaceWarp {
 public:
  virtual ~SpaceWarp() = default;
  // out[i] = S(points[i]); when `normals` is given, out_normals[i] = the warp's rotation at points[i]
  // applied to normals[i]. All buffers on the warp's backend; outputs are resized. Points the warp
  // does not cover are an error only if the implementation says so (e.g. extrapolates instead).
  virtual Status Apply(const Buffer<Float3>& points, Buffer<Float3>& out, const Buffer<Float3>* normals = nullptr,
                       Buffer<Float3>* out_normals = nullptr) const = 0;
};

}  // namespace nrslam
