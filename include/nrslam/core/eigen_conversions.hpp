// nrslam: conversions between the POD element types and Eigen (host code only).
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "nrslam/core/types.hpp"

namespace nrslam {

inline Float3 ToFloat3(const Eigen::Vector3f& v) { return {v.x(), v.y(), v.z()}; }
inline Eigen::Vector3f ToEigen(const Float3& v) { return {v.x, v.y, v.z}; }

// The unit dual quaternion of x -> R x + t.
inline DualQuaternion MakeDualQuaternion(const Eigen::Quaternionf& rotation, const Eigen::Vector3f& t) {
  const Eigen::Quaternionf r = rotation.normalized();
  const Eigen::Quaternionf d = Eigen::Quaternionf(0.f, t.x(), t.y(), t.z()) * r;
  DualQuaternion q;
  q.real[0] = r.w(); q.real[1] = r.x(); q.real[2] = r.y(); q.real[3] = r.z();
  q.dual[0] = 0.5f * d.w(); q.dual[1] = 0.5f * d.x(); q.dual[2] = 0.5f * d.y(); q.dual[3] = 0.5f * d.z();
  return q;
}
inline DualQuaternion MakeDualQuaternion(const Eigen::Isometry3f& T) {
  return MakeDualQuaternion(Eigen::Quaternionf(T.rotation()), T.translation());
}

// The rigid transform of a (possibly non-unit) dual quaternion: both parts divided by |real|.
inline Eigen::Isometry3f ToIsometry(const DualQuaternion& q) {
  const Eigen::Quaternionf r(q.real[0], q.real[1], q.real[2], q.real[3]);
  const float n2 = r.squaredNorm();
  const Eigen::Quaternionf d(q.dual[0], q.dual[1], q.dual[2], q.dual[3]);
  const Eigen::Quaternionf t = d * r.conjugate();
  Eigen::Isometry3f T = Eigen::Isometry3f::Identity();
  T.linear() = r.normalized().toRotationMatrix();
  T.translation() = Eigen::Vector3f(t.x(), t.y(), t.z()) * (2.f / n2);
  return T;
}

}  // namespace nrslam
