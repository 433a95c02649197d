#include "slam/rigid_fit.hpp"

#include <Eigen/LU>
#include <Eigen/SVD>
#include <cmath>
#include <string>

namespace nrslam::slam {

Expected<RigidFit> FitRigid(std::span<const Eigen::Vector3d> a, std::span<const Eigen::Vector3d> b,
                            std::span<const double> w) {
  if (a.size() != b.size())
    return InvalidArgument("FitRigid: " + std::to_string(a.size()) + " source and " + std::to_string(b.size()) +
                           " target points");
  if (!w.empty() && w.size() != a.size())
    return InvalidArgument("FitRigid: " + std::to_string(w.size()) + " weights for " + std::to_string(a.size()) +
                           " points");
  if (a.size() < 3) return InvalidArgument("FitRigid: needs >= 3 points, got " + std::to_string(a.size()));
  double wsum = 0;
  Eigen::Vector3d ca = Eigen::Vector3d::Zero(), cb = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < a.size(); ++i) {
    const double wi = w.empty() ? 1.0 : w[i];
    if (!a[i].allFinite() || !b[i].allFinite() || !std::isfinite(wi) || wi < 0)
      return InvalidArgument("FitRigid: point pair " + std::to_string(i) + " is non-finite or has a negative weight");
    wsum += wi;
    ca += wi * a[i];
    cb += wi * b[i];
  }
  if (!(wsum > 0)) return InvalidArgument("FitRigid: total weight is zero");
  ca /= wsum;
  cb /= wsum;
  Eigen::Matrix3d H = Eigen::Matrix3d::Zero();
  double spread = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    const double wi = w.empty() ? 1.0 : w[i];
    H += wi * (a[i] - ca) * (b[i] - cb).transpose();
    spread += wi * (a[i] - ca).squaredNorm();
  }
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(H, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Vector3d sv = svd.singularValues();
  // Rank < 2 (all points on a line or one point): the rotation about that line is free.
  if (!(spread > 0) || sv(1) <= 1e-12 * std::max(1.0, sv(0)))
    return InvalidArgument("FitRigid: the points are collinear or coincident; the rotation is not determined");
  Eigen::Matrix3d D = Eigen::Matrix3d::Identity();
  const Eigen::Matrix3d VUt = svd.matrixV() * svd.matrixU().transpose();
  if (VUt.determinant() < 0) D(2, 2) = -1;
  RigidFit f;
  f.R = svd.matrixV() * D * svd.matrixU().transpose();
  f.t = cb - f.R * ca;
  double e = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    const double wi = w.empty() ? 1.0 : w[i];
    e += wi * (f.R * a[i] + f.t - b[i]).squaredNorm();
  }
  f.rms = std::sqrt(e / wsum);
  return f;
}

}  // namespace nrslam::slam
