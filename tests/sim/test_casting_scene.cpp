// Tests of the RGB-D casting scene: GT consistency, temperature field and thermal image, depth
// sensor model, growth of the melt, bad options.
#include <catch2/catch.hpp>

#include <opencv2/core.hpp>

#include <algorithm>
#include <cmath>
#include <vector>

#include "nrslam/sim/casting_scene.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

sim::CastingSceneOptions SmallOptions() {
  sim::CastingSceneOptions o;
  o.width = 320;
  o.height = 240;
  o.focal_px = 262.5;
  return o;
}

}  // namespace

TEST_CASE("sim casting: GT depth, canonical (last-frame) points and DeformedPosition agree", "[sim]") {
  const auto o = SmallOptions();
  const int last = 200;
  auto scene = sim::CastingScene::Create(test::CpuContext(), o, last);
  REQUIRE(scene.ok());
  for (int index : {60, last}) {
    auto f = scene->Render(index);
    REQUIRE(f.ok());
    const double t = scene->FrameTime(index);
    int n = 0;
    double worst = 0, worst_last = 0, worst_temp = 0;
    for (int v = 0; v < o.height; v += 3)
      for (int u = 0; u < o.width; u += 3) {
        const double z = f->gt_depth.at<float>(v, u);
        if (z <= 0) continue;
        ++n;
        const cv::Vec3f cf = f->gt_canonical.at<cv::Vec3f>(v, u);
        const Eigen::Vector3d c(cf[0], cf[1], cf[2]);
        const Eigen::Vector3d seen = *f->gt_T_world_camera * scene->intrinsics().Unproject(u, v, z);
        worst = std::max(worst, (scene->DeformedPosition(c, t) - seen).norm());
        if (index == last) worst_last = std::max(worst_last, (c - seen).norm());
        worst_temp = std::max(worst_temp, std::abs(scene->Temperature(c, t) - f->gt_temperature.at<float>(v, u)));
      }
    REQUIRE(n > 3000);
    CHECK(worst < 2e-6);
    CHECK(worst_last < 2e-6);  // canonical = the last-frame configuration
    CHECK(worst_temp < 0.01);
  }
}

TEST_CASE("sim casting: the melt grows, is hot, cools away from the stream; thermal and depth are noisy", "[sim]") {
  const auto o = SmallOptions();
  auto scene = sim::CastingScene::Create(test::CpuContext(), o, 299);
  REQUIRE(scene.ok());
  auto count_hot = [](const io::Frame& f) { return cv::countNonZero(f.gt_temperature > 100.0f); };
  auto f0 = scene->Render(0);
  auto f1 = scene->Render(45);
  auto f2 = scene->Render(150);
  REQUIRE((f0.ok() && f1.ok() && f2.ok()));
  CHECK(count_hot(*f0) == 0);  // nothing poured at t = 0
  CHECK(count_hot(*f1) > 500);
  CHECK(count_hot(*f2) > 1.5 * count_hot(*f1));
  double tmin, tmax;
  cv::minMaxLoc(f2->gt_temperature, &tmin, &tmax);
  CHECK(tmin >= o.ambient_temperature_c - 1e-3);
  CHECK(tmax <= o.pour_temperature_c + 1e-3);
  CHECK(tmax > 0.95 * o.pour_temperature_c);  // under the stream
  // Thermal image = truth + noise of the stated sigma.
  cv::Mat diff = f2->thermal - f2->gt_temperature;
  cv::Scalar mean, sd;
  cv::meanStdDev(diff, mean, sd);
  CHECK(std::abs(mean[0]) < 0.1);
  CHECK(sd[0] == Approx(o.thermal_noise_c).epsilon(0.1));
  // Depth: holes beyond the random dropout; where valid, noise ~ k z^2.
  const cv::Mat& d = f2->depth;
  const cv::Mat& g = f2->gt_depth;
  int surface = 0, holes = 0;
  std::vector<double> normalised;
  for (int v = 0; v < d.rows; ++v)
    for (int u = 0; u < d.cols; ++u) {
      const double zg = g.at<float>(v, u);
      if (zg <= 0) {
        CHECK(d.at<float>(v, u) == 0);
        continue;
      }
      ++surface;
      const double zd = d.at<float>(v, u);
      if (zd == 0) {
        ++holes;
        continue;
      }
      normalised.push_back((zd - zg) / (o.depth_noise_per_m2 * zg * zg));
    }
  REQUIRE(surface > 10000);
  CHECK(holes > o.dropout_fraction * surface * 0.5);
  double s2 = 0;
  for (double x : normalised) s2 += x * x;
  CHECK(std::sqrt(s2 / normalised.size()) == Approx(1.0).epsilon(0.1));
}

TEST_CASE("sim casting: canonical surface carries the last-frame temperature", "[sim]") {
  auto o = SmallOptions();
  o.width = 160;
  o.height = 120;
  o.focal_px = 131.25;
  auto scene = sim::CastingScene::Create(test::CpuContext(), o, 90);
  REQUIRE(scene.ok());
  REQUIRE(scene->Render(90).ok());
  const PointCloud cloud = scene->CanonicalSurface();
  REQUIRE(cloud.size() > 1000);
  REQUIRE(cloud.Validate().ok());
  REQUIRE(cloud.scalars.count("temperature") == 1);
  const auto& temp = cloud.scalars.at("temperature");
  REQUIRE(temp.size() == cloud.size());
  const double t = scene->FrameTime(90);
  for (std::size_t i = 0; i < cloud.size(); i += 997)
    CHECK(temp[i] == Approx(scene->Temperature(cloud.positions[i].cast<double>(), t)).margin(0.01));
  CHECK(*std::max_element(temp.begin(), temp.end()) > 600);
}

TEST_CASE("sim casting: bad options give typed errors naming the field", "[sim]") {
  const Context ctx = test::CpuContext();
  auto expect_field = [&](sim::CastingSceneOptions o, const std::string& field) {
    auto s = sim::CastingScene::Create(ctx, o, 10);
    REQUIRE_FALSE(s.ok());
    CHECK(s.status().code() == StatusCode::kInvalidArgument);
    INFO(s.status().ToString());
    CHECK(s.status().message().find(field) != std::string::npos);
  };
  sim::CastingSceneOptions o;
  { auto b = o; b.width = 3; expect_field(b, "width"); }
  { auto b = o; b.depth_scale = 0; expect_field(b, "depth_scale"); }
  { auto b = o; b.fill_fraction = 1.5; expect_field(b, "fill_fraction"); }
  { auto b = o; b.pour_temperature_c = 10; expect_field(b, "pour_temperature_c"); }
  { auto b = o; b.cooling_tau_s = -1; expect_field(b, "cooling_tau_s"); }
  { auto b = o; b.camera_distance_m = 0.05; expect_field(b, "camera_distance_m"); }
  { auto b = o; b.dropout_fraction = 0.7; expect_field(b, "dropout_fraction"); }
  { auto b = o; b.thermal_noise_c = std::nan(""); expect_field(b, "thermal_noise_c"); }
  auto bad_last = sim::CastingScene::Create(ctx, o, -1);
  REQUIRE_FALSE(bad_last.ok());
  CHECK(bad_last.status().message().find("last_frame") != std::string::npos);
}
