// Tests of the stereo tissue scene: ground-truth consistency between the two views, between frames
// and with the deformation API; deformation amplitudes; determinism; difficulty floors; bad options.
#include <catch2/catch.hpp>

#include <limits>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <unordered_map>
#include <vector>

#include "nrslam/sim/tissue_scene.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

sim::TissueSceneOptions SmallOptions() {
  sim::TissueSceneOptions o;
  o.width = 320;
  o.height = 240;
  o.focal_px = 250;
  return o;
}

sim::TissueScene MakeScene(const sim::TissueSceneOptions& o) {
  auto s = sim::TissueScene::Create(test::CpuContext(), o);
  REQUIRE(s.ok());
  return std::move(s).value();
}

io::Frame RenderFrame(sim::TissueScene& scene, int index, sim::RenderStats* stats = nullptr) {
  auto f = scene.Render(index, stats);
  REQUIRE(f.ok());
  return std::move(f).value();
}

bool HasCanonical(const cv::Vec3f& c) { return c[0] != 0 || c[1] != 0 || c[2] != 0; }

// Bilinear sample of a CV_32FC3 map; false unless all four neighbours are set and agree within
// `spread` metres (no occlusion edge in between).
bool SampleCanonical(const cv::Mat& m, double u, double v, double spread, Eigen::Vector3d* out) {
  const int u0 = static_cast<int>(std::floor(u)), v0 = static_cast<int>(std::floor(v));
  if (u0 < 0 || v0 < 0 || u0 + 1 >= m.cols || v0 + 1 >= m.rows) return false;
  const cv::Vec3f q[4] = {m.at<cv::Vec3f>(v0, u0), m.at<cv::Vec3f>(v0, u0 + 1), m.at<cv::Vec3f>(v0 + 1, u0),
                          m.at<cv::Vec3f>(v0 + 1, u0 + 1)};
  for (const auto& c : q)
    if (!HasCanonical(c) || cv::norm(c - q[0]) > spread) return false;
  const double a = u - u0, b = v - v0;
  const cv::Vec3f r = (1 - b) * ((1 - a) * q[0] + a * q[1]) + b * ((1 - a) * q[2] + a * q[3]);
  *out = Eigen::Vector3d(r[0], r[1], r[2]);
  return true;
}

cv::Vec3d SampleColour(const cv::Mat& img, double u, double v) {
  const int u0 = static_cast<int>(std::floor(u)), v0 = static_cast<int>(std::floor(v));
  const double a = u - u0, b = v - v0;
  auto px = [&](int x, int y) { return cv::Vec3d(img.at<cv::Vec3b>(y, x)); };
  return (1 - b) * ((1 - a) * px(u0, v0) + a * px(u0 + 1, v0)) + b * ((1 - a) * px(u0, v0 + 1) + a * px(u0 + 1, v0 + 1));
}

double Percentile(std::vector<double> v, double p) {
  REQUIRE(!v.empty());
  std::sort(v.begin(), v.end());
  return v[static_cast<std::size_t>(p * (v.size() - 1))];
}

}  // namespace

TEST_CASE("sim tissue: a left pixel reprojected with its GT depth lands on the same surface point in the right image",
          "[sim]") {
  auto o = SmallOptions();
  o.heartbeat = true;
  o.tool = true;
  auto scene = MakeScene(o);
  const io::Frame f = RenderFrame(scene, 45);
  const StereoRig& rig = scene.rig();
  std::vector<double> errors, colour_diff, colour_diff_wrong;
  for (int v = 2; v < o.height - 2; v += 3) {
    for (int u = 2; u < o.width - 2; u += 3) {
      const double z = f.gt_depth.at<float>(v, u);
      if (z <= 0) continue;
      const Eigen::Vector3d p_left = rig.left.Unproject(u, v, z);
      const Eigen::Vector3d p_right = p_left - Eigen::Vector3d(rig.baseline, 0, 0);
      const Eigen::Vector2d uv = rig.left.Project(p_right);
      Eigen::Vector3d c_right;
      if (!SampleCanonical(f.gt_canonical_right, uv.x(), uv.y(), 0.001, &c_right)) continue;
      const cv::Vec3f cl = f.gt_canonical.at<cv::Vec3f>(v, u);
      REQUIRE(HasCanonical(cl));
      errors.push_back((c_right - Eigen::Vector3d(cl[0], cl[1], cl[2])).norm());
      const cv::Vec3d left_colour(f.left.at<cv::Vec3b>(v, u));
      if (cv::norm(left_colour, cv::NORM_INF) > 200) continue;  // skip highlights (view-dependent)
      colour_diff.push_back(cv::norm(left_colour - SampleColour(f.right, uv.x(), uv.y()), cv::NORM_L1) / 3);
      if (uv.x() - 4 >= 0)
        colour_diff_wrong.push_back(cv::norm(left_colour - SampleColour(f.right, uv.x() - 4, uv.y()), cv::NORM_L1) / 3);
    }
  }
  INFO("pairs " << errors.size());
  REQUIRE(errors.size() > 3000);
  // Pixel footprint is ~0.22 mm here; bilinear interpolation of the smooth canonical map is far finer.
  CHECK(Percentile(errors, 0.5) < 5e-6);
  CHECK(Percentile(errors, 0.99) < 3e-5);
  // Colour: the same surface point agrees within sensor noise (sigma 2.5 per image); a wrong
  // disparity (4 px off) does not.
  const double med = Percentile(colour_diff, 0.5);
  const double med_wrong = Percentile(colour_diff_wrong, 0.5);
  INFO("median |dI| " << med << " wrong disparity " << med_wrong);
  CHECK(med < 4.0);
  CHECK(med_wrong > 1.5 * med);
}

TEST_CASE("sim tissue: GT depth, canonical coordinates and DeformedPosition agree within and between frames", "[sim]") {
  auto o = SmallOptions();
  o.heartbeat = true;
  o.tool = true;
  o.trajectory = sim::Trajectory::kOrbit;
  auto scene = MakeScene(o);
  const int fi = 20, fj = 50;
  const io::Frame a = RenderFrame(scene, fi);
  const io::Frame b = RenderFrame(scene, fj);
  const double ti = scene.FrameTime(fi), tj = scene.FrameTime(fj);
  REQUIRE(a.gt_T_world_camera.has_value());
  REQUIRE(b.gt_T_world_camera.has_value());
  CHECK(a.gt_T_world_camera->DistanceTo(scene.T_world_camera(ti)) < 1e-12);
  std::vector<double> within, between;
  int moved = 0;
  for (int v = 1; v < o.height - 1; v += 4) {
    for (int u = 1; u < o.width - 1; u += 4) {
      const double z = a.gt_depth.at<float>(v, u);
      if (z <= 0) continue;
      const cv::Vec3f cf = a.gt_canonical.at<cv::Vec3f>(v, u);
      const Eigen::Vector3d c(cf[0], cf[1], cf[2]);
      // Within frame i: the canonical point, deformed to t_i, is the point the pixel sees.
      const Eigen::Vector3d seen = *a.gt_T_world_camera * scene.rig().left.Unproject(u, v, z);
      within.push_back((scene.DeformedPosition(c, ti) - seen).norm());
      // Between frames: deformed to t_j and projected into frame j, the pixel there shows c.
      const Eigen::Vector3d pj = b.gt_T_world_camera->inverse() * scene.DeformedPosition(c, tj);
      if ((scene.DeformedPosition(c, tj) - scene.DeformedPosition(c, ti)).norm() > 0.0005) ++moved;
      if (pj.z() <= 0) continue;
      const Eigen::Vector2d uv = scene.rig().left.Project(pj);
      Eigen::Vector3d cj;
      if (!SampleCanonical(b.gt_canonical, uv.x(), uv.y(), 0.001, &cj)) continue;
      // The depth there must match too (the point is not hidden).
      const double zj = b.gt_depth.at<float>(static_cast<int>(std::lround(uv.y())), static_cast<int>(std::lround(uv.x())));
      if (std::abs(zj - pj.z()) > 0.001) continue;
      between.push_back((cj - c).norm());
    }
  }
  REQUIRE(within.size() > 2000);
  REQUIRE(between.size() > 1000);
  CHECK(moved > 100);  // the test is not trivially satisfied by a static scene
  CHECK(Percentile(within, 1.0) < 1e-6);  // float storage of depth and canonical coordinates
  CHECK(Percentile(between, 0.5) < 5e-6);
  CHECK(Percentile(between, 0.99) < 5e-5);
}

TEST_CASE("sim tissue: breathing, heartbeat and tool amplitudes show in the GT depth", "[sim]") {
  auto o = SmallOptions();
  o.trajectory = sim::Trajectory::kHover;
  o.hover_tremor_m = 0;  // a static camera: depth changes are the surface's
  o.breathing = false;
  // The largest 3D displacement of a seen surface point between frame 0 and `frame`, from the GT
  // depth of `frame` and the point's canonical (= frame-0 world, static camera) position; and the
  // sign of its depth change there (+1 = away from the camera).
  auto max_change = [&](sim::TissueSceneOptions opt, int frame, double* sign) {
    auto scene = MakeScene(opt);
    const io::Frame f1 = RenderFrame(scene, frame);
    double best = 0;
    *sign = 0;
    for (int v = 0; v < opt.height; ++v)
      for (int u = 0; u < opt.width; ++u) {
        const double z1 = f1.gt_depth.at<float>(v, u);
        if (z1 <= 0) continue;
        const cv::Vec3f c = f1.gt_canonical.at<cv::Vec3f>(v, u);
        const Eigen::Vector3d d = scene.rig().left.Unproject(u, v, z1) - Eigen::Vector3d(c[0], c[1], c[2]);
        if (d.norm() > best) {
          best = d.norm();
          *sign = d.z() > 0 ? 1 : -1;
        }
      }
    return best;
  };
  SECTION("breathing: 3 mm at its peak (t = 2 s)") {
    auto opt = o;
    opt.breathing = true;
    double sign;
    const double d = max_change(opt, 60, &sign);
    CHECK(d == Approx(opt.breathing_amplitude_m).epsilon(0.03));
    CHECK(sign < 0);  // rises towards the camera
    CHECK(opt.breathing_amplitude_m >= 0.002);
  }
  SECTION("heartbeat: 1.5 mm near its peak (t = 0.4 s)") {
    auto opt = o;
    opt.heartbeat = true;
    double sign;
    const double d = max_change(opt, 12, &sign);
    // (0.5 - 0.5 cos(2 pi 1.2 Hz 0.4 s))^3 = 0.988 of the amplitude.
    CHECK(d == Approx(0.988 * opt.heartbeat_amplitude_m).epsilon(0.03));
    CHECK(sign < 0);
  }
  SECTION("tool: 8 mm deep at full push (t = 2 s)") {
    auto opt = o;
    opt.tool = true;
    double sign;
    const double d = max_change(opt, 60, &sign);
    CHECK(d == Approx(opt.tool_depth_m).epsilon(0.03));
    CHECK(sign > 0);  // pushed away from the camera
    CHECK(opt.tool_sigma_m <= 0.006);
  }
  SECTION("no deformation: depth is unchanged") {
    double sign;
    CHECK(max_change(o, 60, &sign) < 1e-6);
  }
}

TEST_CASE("sim tissue: rendering is deterministic for a seed", "[sim]") {
  auto o = SmallOptions();
  o.heartbeat = true;
  auto s1 = MakeScene(o);
  auto s2 = MakeScene(o);
  const io::Frame a = RenderFrame(s1, 7), b = RenderFrame(s2, 7);
  CHECK(cv::norm(a.left, b.left, cv::NORM_INF) == 0);
  CHECK(cv::norm(a.right, b.right, cv::NORM_INF) == 0);
  CHECK(cv::norm(a.gt_depth, b.gt_depth, cv::NORM_INF) == 0);
  CHECK(cv::norm(a.gt_canonical, b.gt_canonical, cv::NORM_INF) == 0);
  // A different thread count gives the same images.
  auto s3 = sim::TissueScene::Create(Context::Cpu(1), o);
  REQUIRE(s3.ok());
  auto c = s3->Render(7);
  REQUIRE(c.ok());
  CHECK(cv::norm(a.left, c->left, cv::NORM_INF) == 0);
  // Another seed changes texture and noise.
  o.seed = 2;
  auto s4 = MakeScene(o);
  const io::Frame d = RenderFrame(s4, 7);
  CHECK(cv::norm(a.left, d.left, cv::NORM_L1) > 1000);
}

TEST_CASE("sim tissue: defaults meet the difficulty floors", "[sim]") {
  const sim::TissueSceneOptions defaults;
  CHECK(defaults.width == 640);
  CHECK(defaults.height == 480);
  CHECK(defaults.baseline_m >= 0.004);
  CHECK(defaults.baseline_m <= 0.0055);
  CHECK(defaults.noise_sigma >= 2.0);
  CHECK(defaults.breathing);
  CHECK(defaults.breathing_amplitude_m >= 0.002);
  CHECK(defaults.tool_depth_m == Approx(0.008));
  CHECK(defaults.tool_sigma_m <= 0.006);
  for (auto traj : {sim::Trajectory::kScan, sim::Trajectory::kOrbit}) {
    auto o = SmallOptions();
    o.trajectory = traj;
    auto scene = MakeScene(o);
    for (int i = 0; i < 300; i += 7) {
      const double step = scene.T_world_camera(scene.FrameTime(i)).DistanceTo(scene.T_world_camera(scene.FrameTime(i + 1)));
      INFO(sim::ToString(traj) << " frame " << i);
      CHECK(step >= 0.0003);
    }
  }
  // Highlights and noise, measured on a full-size default frame.
  auto scene = MakeScene(defaults);
  sim::RenderStats stats;
  const io::Frame f = RenderFrame(scene, 0, &stats);
  CHECK(stats.highlight_fraction >= 0.02);
  CHECK(stats.valid_fraction > 0.5);
  auto quiet = defaults;
  quiet.noise_sigma = 0;
  auto scene0 = MakeScene(quiet);
  const io::Frame g = RenderFrame(scene0, 0);
  cv::Mat diff;
  cv::Mat a, b;
  f.left.convertTo(a, CV_32F);
  g.left.convertTo(b, CV_32F);
  diff = a - b;
  cv::Mat mask = (g.left > 10) & (g.left < 245);  // unclipped
  cv::Scalar mean, sd;
  cv::meanStdDev(diff.reshape(1), mean, sd, mask.reshape(1));
  INFO("measured noise sigma " << sd[0]);
  CHECK(sd[0] >= 2.0);
  CHECK(sd[0] == Approx(defaults.noise_sigma).epsilon(0.1));
}

TEST_CASE("sim tissue: the canonical surface covers what the cameras saw, spacing <= 0.2 mm", "[sim]") {
  auto o = SmallOptions();
  o.heartbeat = true;
  auto scene = MakeScene(o);
  CHECK(scene.CanonicalSurface().empty());
  std::vector<io::Frame> frames;
  for (int i : {0, 40, 80}) frames.push_back(RenderFrame(scene, i));
  const PointCloud cloud = scene.CanonicalSurface();
  REQUIRE(cloud.size() > 10000);
  REQUIRE(cloud.Validate("canonical surface").ok());
  // Hash the points on a 0.5 mm grid; every seen canonical point must have a surface point within
  // 0.15 mm (0.2 mm spacing: the farthest point of a cell is 0.141 mm from its nearest sample).
  const double cell = 0.0005;
  auto key = [&](const Eigen::Vector3d& p) {
    const long x = std::lround(std::floor(p.x() / cell)), y = std::lround(std::floor(p.y() / cell)),
               z = std::lround(std::floor(p.z() / cell));
    return (x * 73856093L) ^ (y * 19349663L) ^ (z * 83492791L);
  };
  std::unordered_multimap<long, int> grid;
  for (std::size_t i = 0; i < cloud.size(); ++i) grid.emplace(key(cloud.positions[i].cast<double>()), static_cast<int>(i));
  int checked = 0, far = 0;
  for (const auto& f : frames) {
    for (const cv::Mat* m : {&f.gt_canonical, &f.gt_canonical_right}) {
      for (int v = 0; v < m->rows; v += 5) {
        for (int u = 0; u < m->cols; u += 5) {
          const cv::Vec3f c = m->at<cv::Vec3f>(v, u);
          if (!HasCanonical(c)) continue;
          const Eigen::Vector3d p(c[0], c[1], c[2]);
          double best = 1e9;
          for (int dx = -1; dx <= 1; ++dx)
            for (int dy = -1; dy <= 1; ++dy)
              for (int dz = -1; dz <= 1; ++dz) {
                auto range = grid.equal_range(key(p + cell * Eigen::Vector3d(dx, dy, dz)));
                for (auto it = range.first; it != range.second; ++it)
                  best = std::min(best, (cloud.positions[static_cast<std::size_t>(it->second)].cast<double>() - p).norm());
              }
          ++checked;
          if (best > 0.00015) ++far;
        }
      }
    }
  }
  REQUIRE(checked > 5000);
  CHECK(far == 0);
}

TEST_CASE("sim tissue: bad options and inputs give typed errors naming the field", "[sim]") {
  const Context ctx = test::CpuContext();
  auto expect_field = [&](sim::TissueSceneOptions o, const std::string& field) {
    auto s = sim::TissueScene::Create(ctx, o);
    REQUIRE_FALSE(s.ok());
    CHECK(s.status().code() == StatusCode::kInvalidArgument);
    INFO(s.status().ToString());
    CHECK(s.status().message().find(field) != std::string::npos);
  };
  sim::TissueSceneOptions o;
  { auto b = o; b.width = 0; expect_field(b, "width"); }
  { auto b = o; b.height = -5; expect_field(b, "height"); }
  { auto b = o; b.focal_px = std::nan(""); expect_field(b, "focal_px"); }
  { auto b = o; b.baseline_m = -0.001; expect_field(b, "baseline_m"); }
  { auto b = o; b.fps = 0; expect_field(b, "fps"); }
  { auto b = o; b.breathing_amplitude_m = 0.5; expect_field(b, "breathing_amplitude_m"); }
  { auto b = o; b.heartbeat_sigma_m = 0; expect_field(b, "heartbeat_sigma_m"); }
  { auto b = o; b.tool_depth_m = -1; expect_field(b, "tool_depth_m"); }
  { auto b = o; b.tool_sigma_m = std::numeric_limits<double>::infinity(); expect_field(b, "tool_sigma_m"); }
  { auto b = o; b.camera_distance_m = 0.01; expect_field(b, "camera_distance_m"); }
  { auto b = o; b.noise_sigma = -1; expect_field(b, "noise_sigma"); }
  { auto b = o; b.vignetting = 1.0; expect_field(b, "vignetting"); }
  { auto b = o; b.motion_blur_samples = 0; expect_field(b, "motion_blur_samples"); }
  {
    auto b = o;
    b.texture_path = "/nonexistent/texture.png";
    auto s = sim::TissueScene::Create(ctx, b);
    REQUIRE_FALSE(s.ok());
    CHECK(s.status().code() == StatusCode::kIoError);
    CHECK(s.status().message().find("/nonexistent/texture.png") != std::string::npos);
  }
  CHECK_FALSE(sim::TissueScene::Create(Context(), o).ok());
  auto scene = MakeScene(SmallOptions());
  auto f = scene.Render(-1);
  REQUIRE_FALSE(f.ok());
  CHECK(f.status().code() == StatusCode::kInvalidArgument);
  CHECK_FALSE(sim::ParseTrajectory("spiral").ok());
  CHECK(sim::ParseTrajectory("orbit").value() == sim::Trajectory::kOrbit);
}

TEST_CASE("sim tissue: motion blur averages over the exposure, ground truth stays at the frame time", "[sim]") {
  auto o = SmallOptions();
  o.camera_speed_m_per_frame = 0.002;  // fast, so blur is visible
  o.noise_sigma = 0;
  auto sharp = MakeScene(o);
  o.motion_blur_samples = 5;
  o.exposure_s = 1.0 / 30;
  auto blurred = MakeScene(o);
  const io::Frame a = RenderFrame(sharp, 10), b = RenderFrame(blurred, 10);
  CHECK(cv::norm(a.gt_depth, b.gt_depth, cv::NORM_INF) == 0);
  // Blur lowers the image's high-frequency energy.
  auto energy = [](const cv::Mat& img) {
    cv::Mat g, lap;
    cv::cvtColor(img, g, cv::COLOR_BGR2GRAY);
    cv::Laplacian(g, lap, CV_32F);
    return cv::norm(lap, cv::NORM_L2SQR);
  };
  CHECK(energy(b.left) < 0.8 * energy(a.left));
}
