#include <catch2/catch.hpp>
#include <cmath>
#include <opencv2/core.hpp>
#include <random>

#include "nrslam/nrslam.hpp"

using namespace nrslam;
using Catch::Detail::Approx;

TEST_CASE("SE3 exp/log round trip, inverse and composition", "[core][se3]") {
  std::mt19937 rng(4);
  std::normal_distribution<double> n(0, 0.7);
  for (int i = 0; i < 100; ++i) {
    SE3::Tangent xi;
    for (int j = 0; j < 6; ++j) xi[j] = n(rng);
    const SE3 T = SE3::Exp(xi);
    CHECK((T.Log() - xi).norm() < 1e-9);
    const SE3 I = T * T.inverse();
    CHECK(I.translation().norm() < 1e-12);
    CHECK(I.AngleTo(SE3()) < 1e-9);
    const Eigen::Vector3d p(n(rng), n(rng), n(rng));
    CHECK(((T * p) - (T.matrix() * p.homogeneous()).head<3>()).norm() < 1e-12);
    auto back = SE3::FromMatrix(T.matrix());
    REQUIRE(back.ok());
    CHECK(back->DistanceTo(T) < 1e-12);
  }
}

TEST_CASE("SE3::FromMatrix rejects non-rigid matrices", "[core][se3]") {
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  m(0, 0) = 2;
  CHECK(SE3::FromMatrix(m).status().code() == StatusCode::kInvalidArgument);
  m = Eigen::Matrix4d::Identity();
  m(0, 0) = -1;  // reflection
  CHECK_FALSE(SE3::FromMatrix(m).ok());
  m = Eigen::Matrix4d::Identity();
  m(1, 3) = std::nan("");
  CHECK_FALSE(SE3::FromMatrix(m).ok());
  m = Eigen::Matrix4d::Identity();
  m(3, 0) = 1;
  CHECK_FALSE(SE3::FromMatrix(m).ok());
}

TEST_CASE("stereo rig converts disparity and depth", "[core][camera]") {
  StereoRig rig;
  rig.left = {640, 480, 500, 500, 320, 240};
  rig.baseline = 0.005;
  REQUIRE(rig.Validate().ok());
  CHECK(rig.DisparityToDepth(25) == Approx(0.1));
  CHECK(rig.DepthToDisparity(0.1) == Approx(25));
  CHECK(rig.DisparityToDepth(0) == 0);
  CHECK(rig.DisparityToDepth(-3) == 0);
  const Eigen::Vector3d p = rig.left.Unproject(100, 50, 0.08);
  CHECK((rig.left.Project(p) - Eigen::Vector2d(100, 50)).norm() < 1e-9);
  StereoRig bad = rig;
  bad.baseline = 0;
  CHECK(bad.Validate().message().find("StereoRig.baseline") != std::string::npos);
  bad = rig;
  bad.left.fy = std::nan("");
  CHECK(bad.Validate().message().find("fy") != std::string::npos);
  bad.left = {};
  CHECK(bad.Validate().message().find("width") != std::string::npos);
}

TEST_CASE("image views wrap cv::Mat without copying and reject bad images", "[core][image]") {
  cv::Mat bgr(48, 64, CV_8UC3, cv::Scalar(1, 2, 3));
  ImageView v(bgr);
  CHECK(v.Validate().ok());
  CHECK(v.format == PixelFormat::kBgr8);
  CHECK(v.data == bgr.data);
  CHECK(v.AsMat().data == bgr.data);
  cv::Mat roi = bgr(cv::Rect(3, 4, 10, 10));
  ImageView vr(roi);
  CHECK(vr.width == 10);
  CHECK(vr.stride_bytes == bgr.step[0]);
  CHECK(vr.row<std::uint8_t>(0) == roi.ptr<std::uint8_t>(0));
  CHECK(ImageView(cv::Mat()).Validate("left image").message().find("left image is empty") != std::string::npos);
  CHECK_FALSE(ImageView(cv::Mat(4, 4, CV_64FC2)).Validate().ok());
  CHECK(ImageView(cv::Mat(4, 4, CV_16UC1)).format == PixelFormat::kDepth16);
}

TEST_CASE("point clouds validate their channels", "[core][pointcloud]") {
  PointCloud pc;
  pc.positions = {{0, 0, 0}, {1, 0, 0}};
  CHECK(pc.Validate().ok());
  pc.normals = {{0, 0, 1}};
  CHECK(pc.Validate().message().find("1 normals for 2 points") != std::string::npos);
  pc.normals = {{0, 0, 1}, {0, 0, 2}};
  CHECK(pc.Validate().message().find("normal 1") != std::string::npos);
  pc.normals.clear();
  pc.scalars["temperature"] = {1.f};
  CHECK(pc.Validate().message().find("temperature") != std::string::npos);
  pc.scalars.clear();
  pc.positions[1].x() = INFINITY;
  CHECK(pc.Validate().message().find("point 1") != std::string::npos);
}

TEST_CASE("dual quaternions round trip rigid transforms", "[core][types]") {
  std::mt19937 rng(9);
  std::normal_distribution<float> n(0, 1);
  for (int i = 0; i < 50; ++i) {
    const Eigen::Quaternionf q = Eigen::Quaternionf(n(rng), n(rng), n(rng), n(rng)).normalized();
    const Eigen::Vector3f t(n(rng), n(rng), n(rng));
    const DualQuaternion dq = MakeDualQuaternion(q, t);
    const Eigen::Isometry3f T = ToIsometry(dq);
    CHECK((T.translation() - t).norm() < 1e-5f);
    CHECK(Eigen::Quaternionf(T.rotation()).angularDistance(q) < 1e-4f);
    // Unit: |r| = 1 and r . d = 0.
    const float rd = dq.real[0] * dq.dual[0] + dq.real[1] * dq.dual[1] + dq.real[2] * dq.dual[2] + dq.real[3] * dq.dual[3];
    CHECK(std::abs(rd) < 1e-5f);
  }
}
