// Internal: weighted least-squares rigid fit (Arun / Umeyama without scale): R, t minimising
// sum_i w_i |R a_i + t - b_i|^2, with det(R) = +1 enforced.
#pragma once

#include <Eigen/Core>
#include <span>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam::slam {

struct RigidFit {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  double rms = 0;  // weighted RMS residual, metres
};

// Errors: size mismatch, fewer than 3 points, non-finite input, non-positive total weight, all
// points (nearly) collinear (the rotation is not determined). `w` empty = all weights 1.
NRSLAM_EXPORT Expected<RigidFit> FitRigid(std::span<const Eigen::Vector3d> a, std::span<const Eigen::Vector3d> b,
                            std::span<const double> w = {});

}  // namespace nrslam::slam
