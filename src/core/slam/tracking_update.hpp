// Internal: the pose and displacement update of EMDQ tracking (PIPELINES.md step 4; the seed's
// eq. 3 and the corrected eq. 4), header-only so that tests can drive it with exact inputs.
#pragma once

#include <Eigen/Core>

namespace nrslam::slam {

struct WorldToCamera {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
};

// Given the pose at t, the fitted motion (R_rel, t_rel) from frame t to t+1 (any fit), returns the
// pose at t+1: R_{t+1} = R_rel R_t, t_{t+1} = R_rel t_t + t_rel (eq. 3).
inline WorldToCamera UpdatePose(const WorldToCamera& at_t, const Eigen::Matrix3d& R_rel, const Eigen::Vector3d& t_rel) {
  return {R_rel * at_t.R, R_rel * at_t.t + t_rel};
}

// Displacement at t+1 of a node seen at x^c_t (camera frame at t) and moved to x^c_{t+1}:
// d_{t+1} = d_t + R_{t+1}^T (x^c_{t+1} - (R_rel x^c_t + t_rel)). With R_{t+1}^T (not the seed's
// R_t^T) the node's predicted position R_{t+1} (x_0 + d_{t+1}) + t_{t+1} equals x^c_{t+1} exactly.
inline Eigen::Vector3d UpdateDisplacement(const Eigen::Vector3d& d_t, const Eigen::Vector3d& xc_t,
                                          const Eigen::Vector3d& xc_t1, const Eigen::Matrix3d& R_rel,
                                          const Eigen::Vector3d& t_rel, const WorldToCamera& at_t1) {
  return d_t + at_t1.R.transpose() * (xc_t1 - (R_rel * xc_t + t_rel));
}

}  // namespace nrslam::slam
