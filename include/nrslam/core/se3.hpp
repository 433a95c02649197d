// nrslam: rigid transforms SE(3) on Eigen, with exp/log.
//
// Frames are named in variable names: T_world_camera maps camera coordinates to world
// coordinates, p_world = T_world_camera * p_camera.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

class NRSLAM_EXPORT SE3 {
 public:
  using Tangent = Eigen::Matrix<double, 6, 1>;  // (rho = translation part, phi = rotation vector)

  SE3() : q_(Eigen::Quaterniond::Identity()), t_(Eigen::Vector3d::Zero()) {}
  SE3(const Eigen::Quaterniond& q, const Eigen::Vector3d& t) : q_(q.normalized()), t_(t) {}
  SE3(const Eigen::Matrix3d& R, const Eigen::Vector3d& t) : q_(Eigen::Quaterniond(R).normalized()), t_(t) {}

  static SE3 Identity() { return {}; }
  // From a 4x4 matrix; the rotation block must be orthonormal with det +1 (within 1e-6), the last
  // row (0 0 0 1), all entries finite.
  static Expected<SE3> FromMatrix(const Eigen::Matrix4d& m);
  // Exponential map: xi = (rho, phi).
  static SE3 Exp(const Tangent& xi);
  Tangent Log() const;

  const Eigen::Quaterniond& rotation() const { return q_; }
  Eigen::Matrix3d rotation_matrix() const { return q_.toRotationMatrix(); }
  const Eigen::Vector3d& translation() const { return t_; }
  Eigen::Matrix4d matrix() const;
  Eigen::Isometry3d isometry() const;

  SE3 inverse() const { return SE3(q_.conjugate(), -(q_.conjugate() * t_)); }
  SE3 operator*(const SE3& o) const { return SE3(q_ * o.q_, q_ * o.t_ + t_); }
  Eigen::Vector3d operator*(const Eigen::Vector3d& p) const { return q_ * p + t_; }

  // Rotation angle (radians) and translation norm of this^-1 * other.
  double AngleTo(const SE3& other) const;
  double DistanceTo(const SE3& other) const { return (other.t_ - t_).norm(); }

 private:
  Eigen::Quaterniond q_;
  Eigen::Vector3d t_;
};

}  // namespace nrslam
