// Synthetic RGB-D frames of analytic scenes for the volume tests (host and CUDA executables).
#pragma once

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <opencv2/core.hpp>

#include "nrslam/nrslam.hpp"

namespace nrslam::test {

// A field over world points (colour channel or temperature).
using Field = std::function<double(const Eigen::Vector3d&)>;

struct Scene {
  // Ray (origin o, unit direction d) -> distance along the ray to the first hit, or NaN.
  std::function<double(const Eigen::Vector3d&, const Eigen::Vector3d&)> hit;
  Field r, g, b, temperature;
};

inline Scene SphereScene(const Eigen::Vector3d& c, double radius) {
  Scene s;
  s.hit = [c, radius](const Eigen::Vector3d& o, const Eigen::Vector3d& d) {
    const Eigen::Vector3d oc = o - c;
    const double b = oc.dot(d);
    const double q = oc.squaredNorm() - radius * radius;
    const double disc = b * b - q;
    if (disc < 0) return std::numeric_limits<double>::quiet_NaN();
    const double t = -b - std::sqrt(disc);
    return t > 0 ? t : std::numeric_limits<double>::quiet_NaN();
  };
  return s;
}

// The plane n . x = offset (n unit).
inline Scene PlaneScene(const Eigen::Vector3d& n, double offset) {
  Scene s;
  s.hit = [n, offset](const Eigen::Vector3d& o, const Eigen::Vector3d& d) {
    const double den = n.dot(d);
    if (std::abs(den) < 1e-12) return std::numeric_limits<double>::quiet_NaN();
    const double t = (offset - n.dot(o)) / den;
    return t > 0 ? t : std::numeric_limits<double>::quiet_NaN();
  };
  return s;
}

inline CameraIntrinsics SmallCamera(int w = 160, int h = 120, double f = 200) {
  CameraIntrinsics k;
  k.width = w;
  k.height = h;
  k.fx = k.fy = f;
  k.cx = (w - 1) / 2.0;
  k.cy = (h - 1) / 2.0;
  return k;
}

// A camera at `eye` looking at `target` (z forward, y roughly along -up).
inline SE3 LookAt(const Eigen::Vector3d& eye, const Eigen::Vector3d& target, Eigen::Vector3d up = Eigen::Vector3d::UnitY()) {
  const Eigen::Vector3d z = (target - eye).normalized();
  if (std::abs(z.dot(up.normalized())) > 0.95) up = Eigen::Vector3d::UnitX();
  const Eigen::Vector3d x = z.cross(up).normalized();
  const Eigen::Vector3d y = z.cross(x);
  Eigen::Matrix3d R;
  R.col(0) = x;
  R.col(1) = y;
  R.col(2) = z;
  return SE3(R, eye);
}

// Renders depth (z along the optical axis), colour and (when the scene has it) thermal.
inline RgbdObservation Render(const Scene& s, const CameraIntrinsics& k, const SE3& T_world_camera) {
  RgbdObservation f;
  f.intrinsics = k;
  f.T_world_camera = T_world_camera;
  f.depth = cv::Mat(k.height, k.width, CV_32FC1, cv::Scalar(0));
  if (s.r) f.color = cv::Mat(k.height, k.width, CV_8UC3, cv::Scalar(0, 0, 0));
  if (s.temperature) f.thermal = cv::Mat(k.height, k.width, CV_32FC1, cv::Scalar(std::nanf("")));
  const Eigen::Matrix3d R = T_world_camera.rotation_matrix();
  const Eigen::Vector3d o = T_world_camera.translation();
  for (int v = 0; v < k.height; ++v)
    for (int u = 0; u < k.width; ++u) {
      const Eigen::Vector3d ray_c((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
      const Eigen::Vector3d d = (R * ray_c).normalized();
      const double t = s.hit(o, d);
      if (!std::isfinite(t)) continue;
      const Eigen::Vector3d p = o + t * d;
      const double z = (T_world_camera.inverse() * p).z();
      f.depth.at<float>(v, u) = static_cast<float>(z);
      if (s.r) {
        auto to8 = [](double x) { return static_cast<std::uint8_t>(std::clamp(std::lround(x), 0L, 255L)); };
        f.color.at<cv::Vec3b>(v, u) = cv::Vec3b(to8(s.b(p)), to8(s.g(p)), to8(s.r(p)));
      }
      if (s.temperature) f.thermal.at<float>(v, u) = static_cast<float>(s.temperature(p));
    }
  return f;
}

// Camera positions around a centre: the 6 axis directions and the 8 cube diagonals.
inline std::vector<SE3> AroundViews(const Eigen::Vector3d& c, double dist) {
  std::vector<SE3> v;
  for (int a = 0; a < 3; ++a)
    for (int s : {-1, 1}) {
      Eigen::Vector3d d = Eigen::Vector3d::Zero();
      d[a] = s;
      v.push_back(LookAt(c + dist * d, c));
    }
  for (int sx : {-1, 1})
    for (int sy : {-1, 1})
      for (int sz : {-1, 1}) v.push_back(LookAt(c + dist * Eigen::Vector3d(sx, sy, sz).normalized(), c));
  return v;
}

// A warp S(x) = R x + t on the host or the device (through host round trips: test use only).
class RigidTestWarp : public SpaceWarp {
 public:
  explicit RigidTestWarp(SE3 s) : s_(s) {}
  Status Apply(const Buffer<Float3>& points, Buffer<Float3>& out, const Buffer<Float3>* normals,
               Buffer<Float3>* out_normals) const override {
    auto h = points.ToHost();
    if (!h.ok()) return h.status();
    const Eigen::Matrix3f R = s_.rotation_matrix().cast<float>();
    const Eigen::Vector3f t = s_.translation().cast<float>();
    for (auto& p : *h) {
      const Eigen::Vector3f q = R * Eigen::Vector3f(p.x, p.y, p.z) + t;
      p = {q.x(), q.y(), q.z()};
    }
    NRSLAM_RETURN_IF_ERROR(out.Upload(*h));
    if (normals != nullptr && out_normals != nullptr) {
      auto hn = normals->ToHost();
      if (!hn.ok()) return hn.status();
      for (auto& p : *hn) {
        const Eigen::Vector3f q = R * Eigen::Vector3f(p.x, p.y, p.z);
        p = {q.x(), q.y(), q.z()};
      }
      NRSLAM_RETURN_IF_ERROR(out_normals->Upload(*hn));
    }
    return Status::Ok();
  }

 private:
  SE3 s_;
};

}  // namespace nrslam::test
