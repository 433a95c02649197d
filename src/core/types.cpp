#include <Eigen/SVD>
#include <cmath>
#include <cstring>
#include <opencv2/core.hpp>

#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/image.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/version.hpp"
#include "validate.hpp"

namespace nrslam {

// ---- version ---------------------------------------------------------------------------------
const char* LibraryVersion() { return NRSLAM_VERSION_STRING; }

std::string BuildSummary() {
  std::string s = std::string("nrslam ") + NRSLAM_VERSION_STRING + ", backends: cpu";
  if (IsCudaCompiled()) s += std::string(", cuda (architectures ") + NRSLAM_CUDA_ARCHITECTURES + ")";
  return s;
}

// ---- camera ----------------------------------------------------------------------------------
Status CameraIntrinsics::Validate() const {
  NRSLAM_OPTION_GT("CameraIntrinsics", width, 0);
  NRSLAM_OPTION_GT("CameraIntrinsics", height, 0);
  NRSLAM_OPTION_FINITE("CameraIntrinsics", fx);
  NRSLAM_OPTION_FINITE("CameraIntrinsics", fy);
  NRSLAM_OPTION_FINITE("CameraIntrinsics", cx);
  NRSLAM_OPTION_FINITE("CameraIntrinsics", cy);
  NRSLAM_OPTION_GT("CameraIntrinsics", fx, 0);
  NRSLAM_OPTION_GT("CameraIntrinsics", fy, 0);
  return Status::Ok();
}

Status StereoRig::Validate() const {
  Status s = left.Validate();
  if (!s.ok()) return s.Prepend("StereoRig.left");
  NRSLAM_OPTION_FINITE("StereoRig", baseline);
  NRSLAM_OPTION_GT("StereoRig", baseline, 0);
  return Status::Ok();
}

// ---- SE3 -------------------------------------------------------------------------------------
namespace {
Eigen::Matrix3d Hat(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}
// Left Jacobian of SO(3) and its inverse.
Eigen::Matrix3d LeftJacobian(const Eigen::Vector3d& phi) {
  const double th = phi.norm();
  const Eigen::Matrix3d W = Hat(phi);
  if (th < 1e-8) return Eigen::Matrix3d::Identity() + 0.5 * W;
  return Eigen::Matrix3d::Identity() + (1 - std::cos(th)) / (th * th) * W +
         (th - std::sin(th)) / (th * th * th) * W * W;
}
}  // namespace

Expected<SE3> SE3::FromMatrix(const Eigen::Matrix4d& m) {
  if (!m.allFinite()) return InvalidArgument("SE3::FromMatrix: matrix has non-finite entries");
  if ((m.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-9)
    return InvalidArgument("SE3::FromMatrix: last row is not (0 0 0 1)");
  const Eigen::Matrix3d R = m.topLeftCorner<3, 3>();
  const double ortho = (R.transpose() * R - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  if (ortho > 1e-6 || std::abs(R.determinant() - 1.0) > 1e-6)
    return InvalidArgument("SE3::FromMatrix: rotation block is not a rotation (|R^T R - I| = " +
                           std::to_string(ortho) + ", det = " + std::to_string(R.determinant()) + ")");
  return SE3(Eigen::Quaterniond(R), m.topRightCorner<3, 1>());
}

SE3 SE3::Exp(const Tangent& xi) {
  const Eigen::Vector3d rho = xi.head<3>(), phi = xi.tail<3>();
  const double th = phi.norm();
  Eigen::Quaterniond q = th < 1e-12 ? Eigen::Quaterniond(1, 0.5 * phi.x(), 0.5 * phi.y(), 0.5 * phi.z())
                                    : Eigen::Quaterniond(Eigen::AngleAxisd(th, phi / th));
  return SE3(q.normalized(), LeftJacobian(phi) * rho);
}

SE3::Tangent SE3::Log() const {
  Eigen::AngleAxisd aa(q_);
  Eigen::Vector3d phi = aa.angle() * aa.axis();
  if (aa.angle() > M_PI) phi = (aa.angle() - 2 * M_PI) * aa.axis();
  Tangent xi;
  xi.head<3>() = LeftJacobian(phi).inverse() * t_;
  xi.tail<3>() = phi;
  return xi;
}

Eigen::Matrix4d SE3::matrix() const {
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  m.topLeftCorner<3, 3>() = q_.toRotationMatrix();
  m.topRightCorner<3, 1>() = t_;
  return m;
}

Eigen::Isometry3d SE3::isometry() const {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = q_.toRotationMatrix();
  T.translation() = t_;
  return T;
}

double SE3::AngleTo(const SE3& other) const { return q_.angularDistance(other.q_); }

// ---- images ----------------------------------------------------------------------------------
std::string_view ToString(PixelFormat f) {
  switch (f) {
    case PixelFormat::kUnknown: return "unknown";
    case PixelFormat::kGray8: return "gray8";
    case PixelFormat::kRgb8: return "rgb8";
    case PixelFormat::kBgr8: return "bgr8";
    case PixelFormat::kDepth16: return "depth16";
    case PixelFormat::kFloat32: return "float32";
  }
  return "unknown";
}

int BytesPerPixel(PixelFormat f) {
  switch (f) {
    case PixelFormat::kGray8: return 1;
    case PixelFormat::kRgb8:
    case PixelFormat::kBgr8: return 3;
    case PixelFormat::kDepth16: return 2;
    case PixelFormat::kFloat32: return 4;
    default: return 0;
  }
}

ImageView::ImageView(const cv::Mat& m)
    : data(m.data), width(m.cols), height(m.rows), stride_bytes(m.step[0]) {
  if (m.dims > 2) {
    data = nullptr;
    return;
  }
  switch (m.type()) {
    case CV_8UC1: format = PixelFormat::kGray8; break;
    case CV_8UC3: format = PixelFormat::kBgr8; break;
    case CV_16UC1: format = PixelFormat::kDepth16; break;
    case CV_32FC1: format = PixelFormat::kFloat32; break;
    default: format = PixelFormat::kUnknown;
  }
}

Status ImageView::Validate(std::string_view what) const {
  const std::string w(what);
  if (data == nullptr || width <= 0 || height <= 0)
    return InvalidArgument(w + " is empty (" + std::to_string(width) + " x " + std::to_string(height) + ")");
  if (format == PixelFormat::kUnknown)
    return InvalidArgument(w + " has an unsupported pixel type (use 8-bit gray/BGR, 16-bit depth or float32)");
  if (stride_bytes < static_cast<std::size_t>(width) * BytesPerPixel(format))
    return InvalidArgument(w + " has a row stride of " + std::to_string(stride_bytes) + " bytes, less than its width");
  return Status::Ok();
}

cv::Mat ImageView::AsMat() const {
  int type = CV_8UC1;
  switch (format) {
    case PixelFormat::kRgb8:
    case PixelFormat::kBgr8: type = CV_8UC3; break;
    case PixelFormat::kDepth16: type = CV_16UC1; break;
    case PixelFormat::kFloat32: type = CV_32FC1; break;
    default: break;
  }
  return cv::Mat(height, width, type, const_cast<std::uint8_t*>(data), stride_bytes);
}

// ---- point cloud -----------------------------------------------------------------------------
Status PointCloud::Validate(std::string_view what) const {
  const std::string w(what);
  const std::size_t n = positions.size();
  if (!normals.empty() && normals.size() != n)
    return InvalidArgument(w + ": " + std::to_string(normals.size()) + " normals for " + std::to_string(n) + " points");
  if (!colors.empty() && colors.size() != n)
    return InvalidArgument(w + ": " + std::to_string(colors.size()) + " colours for " + std::to_string(n) + " points");
  for (const auto& [name, values] : scalars)
    if (values.size() != n)
      return InvalidArgument(w + ": scalar '" + name + "' has " + std::to_string(values.size()) + " values for " +
                             std::to_string(n) + " points");
  for (std::size_t i = 0; i < n; ++i)
    if (!positions[i].allFinite())
      return InvalidArgument(w + ": point " + std::to_string(i) + " has non-finite coordinates");
  for (std::size_t i = 0; i < normals.size(); ++i)
    if (!normals[i].allFinite() || std::abs(normals[i].norm() - 1.f) > 1e-3f)
      return InvalidArgument(w + ": normal " + std::to_string(i) + " is not a finite unit vector");
  return Status::Ok();
}

}  // namespace nrslam
