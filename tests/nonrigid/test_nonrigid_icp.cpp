// Projective ICP and dense association on a rendered bumpy surface with a known rigid motion.
#include <catch2/catch.hpp>
#include <cmath>

#include "nonrigid/nonrigid_synth.hpp"
#include "nrslam/volumetric/dense_association.hpp"
#include "nrslam/volumetric/projective_icp.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {
SE3 TruePose() {
  return SE3(Eigen::Quaterniond(Eigen::AngleAxisd(3.0 * M_PI / 180, Eigen::Vector3d(0.3, -1, 0.4).normalized())),
             Eigen::Vector3d(0.005, -0.003, 0.008));
}
}  // namespace

TEST_CASE("projective ICP recovers a known rigid motion", "[nonrigid][icp]") {
  const Context ctx = test::CpuContext();
  const CameraIntrinsics K = test::SmallCamera(320, 240);
  test::BumpySurface surf;
  const auto depth = surf.Render(K);
  std::vector<Eigen::Vector3f> pc, nc;
  surf.Sample(120, 0.06, &pc, &nc);
  // Model points: the camera-frame surface moved by the inverse of the true pose.
  const SE3 T = TruePose();
  const SE3 Ti = T.inverse();
  std::vector<Eigen::Vector3f> pm(pc.size()), nm(pc.size());
  for (std::size_t i = 0; i < pc.size(); ++i) {
    pm[i] = (Ti * pc[i].cast<double>()).cast<float>();
    nm[i] = (Ti.rotation() * nc[i].cast<double>()).cast<float>();
  }
  auto P = Buffer<Float3>::FromHost(ctx, test::AsF3(pm)).value();
  auto N = Buffer<Float3>::FromHost(ctx, test::AsF3(nm)).value();
  auto D = Buffer<float>::FromHost(ctx, depth).value();
  auto icp = ProjectiveIcp::Create(ctx).value();
  auto r = icp.Align(P, N, D, K);
  REQUIRE(r.ok());
  CHECK(r->converged);
  CHECK_FALSE(r->degenerate);
  CHECK(r->inliers > 10000);
  CHECK(r->rms < 2e-4);
  CHECK(r->pose.AngleTo(T) < 0.05 * M_PI / 180);
  CHECK(r->pose.DistanceTo(T) < 2e-4);
  CHECK(r->inliers_per_level.size() == 3);

  // Bad input: depth size, normals size, pose, backend.
  auto D2 = Buffer<float>::FromHost(ctx, std::vector<float>(10)).value();
  CHECK(icp.Align(P, N, D2, K).status().code() == StatusCode::kInvalidArgument);
  auto N2 = Buffer<Float3>::FromHost(ctx, std::vector<Float3>(3)).value();
  CHECK(icp.Align(P, N2, D, K).status().code() == StatusCode::kInvalidArgument);
  const SE3 nan_pose(Eigen::Quaterniond::Identity(), Eigen::Vector3d(NAN, 0, 0));
  CHECK(icp.Align(P, N, D, K, nan_pose).status().code() == StatusCode::kInvalidArgument);
  // No overlap at all: too few pairs is kNotConverged.
  const SE3 away(Eigen::Quaterniond::Identity(), Eigen::Vector3d(1.0, 0, 0));
  CHECK(icp.Align(P, N, D, K, away).status().code() == StatusCode::kNotConverged);
  ProjectiveIcpOptions bad;
  bad.iterations = {1, 2};
  CHECK(bad.Validate().code() == StatusCode::kInvalidArgument);
  bad = {};
  bad.max_view_angle_deg = 120;
  CHECK(bad.Validate().message().find("max_view_angle_deg") != std::string::npos);
}

TEST_CASE("projective ICP flags a plane as degenerate", "[nonrigid][icp]") {
  const Context ctx = test::CpuContext();
  const CameraIntrinsics K = test::SmallCamera();
  test::BumpySurface plane;
  plane.a = 0;
  plane.curv = 0;
  const auto depth = plane.Render(K);
  std::vector<Eigen::Vector3f> pc, nc;
  plane.Sample(60, 0.05, &pc, &nc);
  for (auto& p : pc) p.z() -= 0.002f;  // 2 mm in front
  auto P = Buffer<Float3>::FromHost(ctx, test::AsF3(pc)).value();
  auto N = Buffer<Float3>::FromHost(ctx, test::AsF3(nc)).value();
  auto D = Buffer<float>::FromHost(ctx, depth).value();
  auto r = ProjectiveIcp::Create(ctx).value().Align(P, N, D, K);
  REQUIRE(r.ok());
  CHECK(r->degenerate);
  CHECK(r->pose.translation().z() == Catch::Detail::Approx(0.002).margin(1e-5));
  CHECK(std::abs(r->pose.translation().x()) < 1e-5);
}

TEST_CASE("dense association applies the distance, normal and view filters", "[nonrigid][association]") {
  const Context ctx = test::CpuContext();
  const CameraIntrinsics K = test::SmallCamera();
  test::BumpySurface plane;
  plane.a = 0;
  plane.curv = 0;  // z = 0.5, normal (0, 0, -1)
  const auto depth = plane.Render(K);
  std::vector<Eigen::Vector3f> p, n;
  // 0: on the surface, 3 mm in front -> kept; 1: 3 cm in front -> distance; 2: normal flipped ->
  // normal; 3: off the image -> no depth; 4: normal at 60 deg -> normal (45 deg limit).
  p.emplace_back(0.01f, 0.005f, 0.497f);
  n.emplace_back(0.f, 0.f, -1.f);
  p.emplace_back(0.01f, 0.005f, 0.47f);
  n.emplace_back(0.f, 0.f, -1.f);
  p.emplace_back(0.01f, 0.005f, 0.5f);
  n.emplace_back(0.f, 0.f, 1.f);
  p.emplace_back(1.0f, 0.0f, 0.5f);
  n.emplace_back(0.f, 0.f, -1.f);
  p.emplace_back(0.f, 0.f, 0.5f);
  n.emplace_back(std::sin(1.05f), 0.f, -std::cos(1.05f));
  auto P = Buffer<Float3>::FromHost(ctx, test::AsF3(p)).value();
  auto N = Buffer<Float3>::FromHost(ctx, test::AsF3(n)).value();
  auto D = Buffer<float>::FromHost(ctx, depth).value();
  auto da = DenseAssociation::Create(ctx).value();
  Buffer<DenseMatch> out;
  auto st = da.Associate(P, N, D, K, SE3(), out);
  REQUIRE(st.ok());
  CHECK(st->kept == 1);
  CHECK(st->rejected_distance == 1);
  CHECK(st->rejected_normal == 2);
  CHECK(st->no_depth == 1);
  const auto m = out.ToHost().value();
  CHECK(m[0].weight == 1.f);
  CHECK(m[0].target.z == Catch::Detail::Approx(0.5).margin(1e-6));
  CHECK(m[0].normal.z == Catch::Detail::Approx(-1.0).margin(1e-5));
  CHECK(m[1].weight == 0.f);

  // View angle: a steep plane seen at a grazing angle (tilted 80 degrees about y).
  DenseAssociationOptions vo;
  vo.max_view_angle_deg = 60;
  vo.max_normal_angle_deg = 180;
  vo.max_depth_jump = 1.0;
  vo.max_distance = 0.05;
  auto dv = DenseAssociation::Create(ctx, vo).value();
  std::vector<float> steep(static_cast<std::size_t>(K.width) * K.height);
  const double tilt = std::tan(80 * M_PI / 180);
  for (int v = 0; v < K.height; ++v)
    for (int u = 0; u < K.width; ++u) {
      const double dx = (u - K.cx) / K.fx;  // z = 0.5 + tilt * x, x = z dx
      steep[static_cast<std::size_t>(v) * K.width + u] = static_cast<float>(0.5 / (1 - tilt * dx));
    }
  auto DS = Buffer<float>::FromHost(ctx, steep).value();
  std::vector<Eigen::Vector3f> q = {{0.f, 0.f, 0.5f}};
  auto Q = Buffer<Float3>::FromHost(ctx, test::AsF3(q)).value();
  auto st2 = dv.Associate(Q, Buffer<Float3>::FromHost(ctx, std::vector<Float3>{{0, 0, -1}}).value(), DS, K, SE3(), out);
  REQUIRE(st2.ok());
  CHECK(st2->rejected_view == 1);

  // Errors.
  CHECK(da.Associate(P, Buffer<Float3>::FromHost(ctx, std::vector<Float3>(2)).value(), D, K, SE3(), out).status().code() ==
        StatusCode::kInvalidArgument);
  CHECK(da.Associate(P, N, Buffer<float>::FromHost(ctx, std::vector<float>(5)).value(), K, SE3(), out).status().code() ==
        StatusCode::kInvalidArgument);
  DenseAssociationOptions bad;
  bad.max_distance = 0;
  CHECK(DenseAssociation::Create(ctx, bad).status().message().find("max_distance") != std::string::npos);
}
