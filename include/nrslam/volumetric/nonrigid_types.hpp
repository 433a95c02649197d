// nrslam: plain element types of the volumetric non-rigid tracker (grid field, ICP, dense
// association, solver). PODs without Eigen: they live in Buffers on any backend and are read by
// device kernels.
#pragma once

#include <cstdint>
#include <type_traits>

#include "nrslam/core/types.hpp"

namespace nrslam {

// A unit quaternion (Hamilton, w first), the rotation of a grid node.
struct Quat4 {
  float w = 1, x = 0, y = 0, z = 0;
};
static_assert(sizeof(Quat4) == 16 && std::is_trivially_copyable_v<Quat4>);

// One dense correspondence of a warped sample with the depth map (DenseAssociation), expressed in
// the frame of the warped samples. weight = 0: rejected (then `target`/`normal` are unspecified).
struct DenseMatch {
  Float3 target;        // the depth map's point, metres
  Float3 normal;        // the depth map's unit normal at the target (facing the camera)
  float weight = 0;     // confidence in [0, 1]; 0 = no correspondence
};
static_assert(std::is_trivially_copyable_v<DenseMatch>);

}  // namespace nrslam
