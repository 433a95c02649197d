// nrslam: pinhole intrinsics and the rectified stereo rig.
#pragma once

#include <Eigen/Core>
#include <string>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

// Pinhole camera, pixels; (u, v) = (fx x/z + cx, fy y/z + cy). Pixel centres at integer
// coordinates (OpenCV convention).
struct CameraIntrinsics {
  int width = 0;
  int height = 0;
  double fx = 0, fy = 0, cx = 0, cy = 0;

  // width, height > 0; fx, fy > 0 and finite; cx, cy finite.
  NRSLAM_EXPORT Status Validate() const;

  Eigen::Vector2d Project(const Eigen::Vector3d& p_camera) const {
    return {fx * p_camera.x() / p_camera.z() + cx, fy * p_camera.y() / p_camera.z() + cy};
  }
  // The camera-frame point at depth z (along the optical axis) seen at pixel (u, v).
  Eigen::Vector3d Unproject(double u, double v, double z) const {
    return {(u - cx) / fx * z, (v - cy) / fy * z, z};
  }
  Eigen::Matrix3d K() const {
    Eigen::Matrix3d k;
    k << fx, 0, cx, 0, fy, cy, 0, 0, 1;
    return k;
  }
  bool Contains(double u, double v) const {
    return u >= -0.5 && v >= -0.5 && u < width - 0.5 && v < height - 0.5;
  }
};

// A rectified stereo pair: both cameras share `left` intrinsics, the right camera sits at +baseline
// along the left camera's x axis (x_right = x_left - disparity).
struct StereoRig {
  CameraIntrinsics left;
  double baseline = 0;  // metres, > 0

  NRSLAM_EXPORT Status Validate() const;

  // z = fx b / d; returns 0 for d <= 0 (no depth).
  double DisparityToDepth(double disparity_px) const {
    return disparity_px > 0 ? left.fx * baseline / disparity_px : 0.0;
  }
  // d = fx b / z; returns 0 for z <= 0.
  double DepthToDisparity(double depth_m) const {
    return depth_m > 0 ? left.fx * baseline / depth_m : 0.0;
  }
};

}  // namespace nrslam
