#include <catch2/catch.hpp>

#include <Eigen/Geometry>
#include <random>

#include "slam/rigid_fit.hpp"

using namespace nrslam;
using Catch::Detail::Approx;

TEST_CASE("FitRigid recovers a known rigid motion with det +1", "[slam][rigid]") {
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> u(-0.02, 0.02);
  const Eigen::Matrix3d R = Eigen::AngleAxisd(0.4, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  const Eigen::Vector3d t(0.01, -0.02, 0.005);
  std::vector<Eigen::Vector3d> a, b;
  for (int i = 0; i < 50; ++i) {
    a.emplace_back(u(rng), u(rng), 0.06 + u(rng));
    b.push_back(R * a.back() + t);
  }
  auto f = slam::FitRigid(a, b);
  REQUIRE(f.ok());
  CHECK((f->R - R).norm() < 1e-9);
  CHECK((f->t - t).norm() < 1e-9);
  CHECK(f->R.determinant() == Approx(1.0));
  CHECK(f->rms < 1e-9);
}

TEST_CASE("FitRigid never returns a reflection", "[slam][rigid]") {
  // A mirrored planar set: the unconstrained optimum is a reflection; the fit must stay a rotation.
  std::vector<Eigen::Vector3d> a{{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {1, 1, 0.1}}, b;
  for (const auto& p : a) b.emplace_back(p.x(), p.y(), -p.z());
  auto f = slam::FitRigid(a, b);
  REQUIRE(f.ok());
  CHECK(f->R.determinant() == Approx(1.0));
}

TEST_CASE("FitRigid rejects bad input", "[slam][rigid]") {
  std::vector<Eigen::Vector3d> a{{0, 0, 0}, {1, 0, 0}, {2, 0, 0}}, b = a;
  CHECK(slam::FitRigid(a, b).status().code() == StatusCode::kInvalidArgument);  // collinear
  std::vector<Eigen::Vector3d> two{{0, 0, 0}, {1, 0, 0}};
  CHECK(slam::FitRigid(two, two).status().code() == StatusCode::kInvalidArgument);
  std::vector<Eigen::Vector3d> c{{0, 0, 0}, {1, 0, 0}, {0, 1, 0}}, d = c;
  d[1].x() = std::nan("");
  auto r = slam::FitRigid(c, d);
  CHECK(r.status().code() == StatusCode::kInvalidArgument);
  CHECK(r.status().message().find("pair 1") != std::string::npos);
  std::vector<Eigen::Vector3d> e(4, Eigen::Vector3d::Zero());
  CHECK(!slam::FitRigid(c, e).ok());  // size mismatch
}
