#include <catch2/catch.hpp>
#include <random>

#include "io/io_test_util.hpp"
#include "nrslam/io/trajectory.hpp"

using namespace nrslam;

TEST_CASE("TUM trajectory round-trips exactly", "[io][tum]") {
  test::TempDir tmp("tum");
  std::mt19937 rng(3);
  std::normal_distribution<double> g(0, 1);
  std::vector<io::TimedPose> poses;
  for (int i = 0; i < 50; ++i) {
    SE3::Tangent xi;
    for (int k = 0; k < 6; ++k) xi[k] = g(rng) * 0.3;
    poses.push_back({1305031102.175304 + i / 30.0, SE3::Exp(xi)});
  }
  REQUIRE(io::WriteTumTrajectory(tmp / "t.txt", poses).ok());
  auto back = io::ReadTumTrajectory(tmp / "t.txt");
  REQUIRE(back.ok());
  REQUIRE(back->size() == poses.size());
  for (std::size_t i = 0; i < poses.size(); ++i) {
    REQUIRE((*back)[i].timestamp == poses[i].timestamp);
    REQUIRE(((*back)[i].T_world_camera.translation() - poses[i].T_world_camera.translation()).norm() < 1e-15);
    REQUIRE(poses[i].T_world_camera.AngleTo((*back)[i].T_world_camera) < 1e-9);
  }
}

TEST_CASE("TUM reader accepts comments and blank lines (TUM groundtruth.txt layout)", "[io][tum]") {
  test::TempDir tmp("tum");
  test::WriteText(tmp / "g.txt",
                  "# ground truth trajectory\n# file: 'x.bag'\n# timestamp tx ty tz qx qy qz qw\n\n"
                  "1305031098.6659 1.3563 0.6305 1.6380 0.6132 0.5962 -0.3311 -0.3986\r\n"
                  "1305031098.6758 1.3543 0.6306 1.6360 0.6129 0.5966 -0.3316 -0.3980\n");
  auto r = io::ReadTumTrajectory(tmp / "g.txt");
  REQUIRE(r.ok());
  REQUIRE(r->size() == 2);
  REQUIRE((*r)[1].T_world_camera.translation().x() == Approx(1.3543));
  REQUIRE((*r)[0].T_world_camera.rotation().w() == Approx(-0.3986).epsilon(1e-3));
}

TEST_CASE("TUM bad lines are typed errors naming file and line", "[io][tum]") {
  test::TempDir tmp("tum");
  SECTION("missing file") {
    REQUIRE(io::ReadTumTrajectory(tmp / "no.txt").status().code() == StatusCode::kNotFound);
  }
  SECTION("wrong field count") {
    test::WriteText(tmp / "a.txt", "# c\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n");
    auto r = io::ReadTumTrajectory(tmp / "a.txt");
    REQUIRE(r.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(r.status().message(), Catch::Contains("a.txt") && Catch::Contains("line 3") && Catch::Contains("8 fields"));
  }
  SECTION("not a number") {
    test::WriteText(tmp / "b.txt", "0 0 0 zero 0 0 0 1\n");
    REQUIRE_THAT(io::ReadTumTrajectory(tmp / "b.txt").status().message(),
                 Catch::Contains("line 1") && Catch::Contains("zero"));
  }
  SECTION("non-unit quaternion") {
    test::WriteText(tmp / "c.txt", "0 0 0 0 0 0 0 1.01\n");
    REQUIRE_THAT(io::ReadTumTrajectory(tmp / "c.txt").status().message(), Catch::Contains("quaternion norm"));
  }
  SECTION("writer rejects non-finite poses") {
    std::vector<io::TimedPose> p(1);
    p[0].timestamp = NAN;
    REQUIRE(io::WriteTumTrajectory(tmp / "d.txt", p).code() == StatusCode::kInvalidArgument);
  }
}
