// nrslam: dense projective association of warped model samples with a depth map (pipeline 2
// step 4). Each sample (point + unit normal, in frame "model") is moved by the pose (model ->
// camera), projected to the nearest pixel and paired with the back-projected depth there. The pair
// is kept only if
//   distance     |p - q|                              < max_distance      (epsilon_d)
//   normal angle angle(n_p, n_q)                      < max_normal_angle  (epsilon_n)
//   view angle   angle(n_q, direction q -> camera)    < max_view_angle    (epsilon_v)
// else its weight is 0. The depth map's normal n_q comes from central differences of the
// back-projected neighbours (invalid neighbours or a depth jump > max_depth_jump: no normal, no
// pair). Kept pairs get weight 1 (or a smooth confidence, see `confidence`). The output target and
// normal are mapped back into the model frame, so they pair with the samples directly.
#pragma once

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/volumetric/nonrigid_types.hpp"

namespace nrslam {

struct NRSLAM_EXPORT DenseAssociationOptions {
  double max_distance = 0.01;          // metres, > 0
  double max_normal_angle_deg = 45;    // (0, 180]
  double max_view_angle_deg = 75;      // (0, 90]
  double min_depth = 0.05, max_depth = 10.0;
  double max_depth_jump = 0.01;        // metres, > 0: neighbours farther in depth give no normal
  // true: weight = (1 - d^2/eps_d^2) * cos(normal angle) (in (0, 1]); false: 1 for kept pairs.
  bool confidence = false;
  Status Validate() const;
};

struct DenseAssociationStats {
  std::size_t samples = 0, kept = 0;
  std::size_t no_depth = 0;            // off the image, behind the camera, invalid depth or normal
  std::size_t rejected_distance = 0, rejected_normal = 0, rejected_view = 0;
};

class NRSLAM_EXPORT DenseAssociation {
 public:
  static Expected<DenseAssociation> Create(const Context& ctx, const DenseAssociationOptions& options = {});

  // out[i] for every sample i (resized). Buffers on the context's backend; depth has
  // width * height floats (metres, 0 / NaN = none). Errors: size mismatch, bad intrinsics,
  // non-finite pose.
  Expected<DenseAssociationStats> Associate(const Buffer<Float3>& points, const Buffer<Float3>& normals,
                                            const Buffer<float>& depth, const CameraIntrinsics& intrinsics,
                                            const SE3& pose, Buffer<DenseMatch>& out) const;

  const DenseAssociationOptions& options() const { return options_; }

 private:
  Context ctx_;
  DenseAssociationOptions options_;
};

}  // namespace nrslam
