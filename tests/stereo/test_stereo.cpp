// Stereo matcher: options, bad inputs, synthetic ground truth, specular/texture-poor handling,
// depth and point clouds, and the shared real pairs (skipped when the data is absent).
#include <catch2/catch.hpp>
#include <cmath>
#include <filesystem>

#include <opencv2/imgcodecs.hpp>

#include "nrslam/stereo/stereo_matcher.hpp"
#include "stereo/stereo_compare.hpp"
#include "stereo/stereo_synth.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

StereoResult Run(const cv::Mat& l, const cv::Mat& r, const StereoOptions& o) { return test::RunStereo(l, r, o); }

// bad-t percentage and density over pixels with GT > 0; invalid pixels count as bad.
void Score(const cv::Mat& disp, const cv::Mat& valid, const cv::Mat& gt, float t, double* bad, double* density) {
  long n = 0, nbad = 0, nvalid = 0;
  for (int y = 0; y < gt.rows; ++y)
    for (int x = 0; x < gt.cols; ++x) {
      const float g = gt.at<float>(y, x);
      if (!(g > 0) || !std::isfinite(g)) continue;
      ++n;
      if (!valid.at<std::uint8_t>(y, x)) {
        ++nbad;
        continue;
      }
      ++nvalid;
      if (std::fabs(disp.at<float>(y, x) - g) > t) ++nbad;
    }
  *bad = 100.0 * nbad / std::max(1L, n);
  *density = 100.0 * nvalid / std::max(1L, n);
}

}  // namespace

TEST_CASE("StereoOptions: defaults and presets validate, bad fields are named", "[stereo]") {
  CHECK(StereoOptions{}.Validate().ok());
  CHECK(StereoOptions::Fast().Validate().ok());
  CHECK(StereoOptions::Accurate().Validate().ok());
  auto bad = [](auto mutate, const char* field) {
    StereoOptions o;
    mutate(o);
    const Status s = o.Validate();
    CHECK(s.code() == StatusCode::kInvalidArgument);
    CHECK_THAT(s.message(), Catch::Contains(field));
  };
  bad([](StereoOptions& o) { o.max_disparity = o.min_disparity; }, "max_disparity");
  bad([](StereoOptions& o) { o.min_disparity = 10, o.max_disparity = 5; }, "max_disparity");
  bad([](StereoOptions& o) { o.max_disparity = 2000; }, "max_disparity");
  bad([](StereoOptions& o) { o.num_paths = 6; }, "num_paths");
  bad([](StereoOptions& o) { o.p1 = -1; }, "p1");
  bad([](StereoOptions& o) { o.p2 = o.p1; }, "p2");
  bad([](StereoOptions& o) { o.p2 = 5000; }, "p2");
  bad([](StereoOptions& o) { o.p2_edge_gamma = -1; }, "p2_edge_gamma");
  bad([](StereoOptions& o) { o.uniqueness_ratio = 100; }, "uniqueness_ratio");
  bad([](StereoOptions& o) { o.lr_max_diff = -1; }, "lr_max_diff");
  bad([](StereoOptions& o) { o.speckle_window = -3; }, "speckle_window");
  bad([](StereoOptions& o) { o.speckle_range = 0; }, "speckle_range");
  bad([](StereoOptions& o) { o.speckle_range = NAN; }, "speckle_range");
  bad([](StereoOptions& o) { o.saturation_level = 0; }, "saturation_level");
  bad([](StereoOptions& o) { o.min_texture = -1; }, "min_texture");
  bad([](StereoOptions& o) { o.min_texture = INFINITY; }, "min_texture");
  bad([](StereoOptions& o) { o.subpixel = static_cast<SubpixelMethod>(7); }, "subpixel");
  CHECK(ParseSubpixelMethod("Parabola").value() == SubpixelMethod::kParabola);
  CHECK_FALSE(ParseSubpixelMethod("cubic").ok());
  CHECK(StereoMatcher::Create(Context(), {}).status().code() == StatusCode::kInvalidArgument);
  StereoOptions o;
  o.num_paths = 5;
  CHECK(StereoMatcher::Create(test::CpuContext(), o).status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("StereoMatcher: bad inputs give typed errors", "[stereo]") {
  StereoOptions o;
  o.max_disparity = 32;
  auto m = StereoMatcher::Create(test::CpuContext(), o);
  REQUIRE(m.ok());
  const cv::Mat a = test::RandomTexture(64, 48, 1);
  auto expect = [&](const cv::Mat& l, const cv::Mat& r, const char* text) {
    auto res = m->Compute(l, r);
    REQUIRE_FALSE(res.ok());
    CHECK(res.status().code() == StatusCode::kInvalidArgument);
    CHECK_THAT(res.status().message(), Catch::Contains(text));
  };
  expect(cv::Mat(), a, "left image is empty");
  expect(a, cv::Mat(), "right image is empty");
  expect(a, test::RandomTexture(63, 48, 2), "64x48 but right image is 63x48");
  cv::Mat colour;
  cv::cvtColor(a, colour, cv::COLOR_GRAY2BGR);
  expect(a, colour, "differs from right image format");
  cv::Mat f32;
  a.convertTo(f32, CV_32F);
  expect(f32, f32, "not supported");
  cv::Mat c16(48, 64, CV_16UC3, cv::Scalar(0));
  expect(c16, c16, "left image");
  const cv::Mat narrow = test::RandomTexture(20, 48, 3);
  expect(narrow, narrow, "max_disparity = 32 is wider than the image");
  StereoOptions neg;
  neg.min_disparity = -80;
  neg.max_disparity = 8;
  auto mn = StereoMatcher::Create(test::CpuContext(), neg);
  REQUIRE(mn.ok());
  auto res = mn->Compute(a, a);
  REQUIRE_FALSE(res.ok());
  CHECK_THAT(res.status().message(), Catch::Contains("min_disparity = -80"));
}

TEST_CASE("StereoMatcher: constant disparity on random texture is exact", "[stereo]") {
  const auto pair = test::PlanePair(160, 120, 12.0, 0.0, 0.0, 7);
  StereoOptions o;
  o.max_disparity = 32;
  const auto paths = GENERATE(4, 8);
  o.num_paths = paths;
  const StereoResult r = Run(pair.left, pair.right, o);
  CHECK(r.backend == BackendKind::kCpu);
  double density = 0;
  // Sub-pixel refinement of an asymmetric cost curve moves integer disparities by < 0.5 px.
  const double good = test::FractionWithin(r.disparity, r.valid, pair.disparity, 0.5f, 32, &density);
  CHECK(good >= 0.99);
  CHECK(density >= 0.95);
  o.subpixel = SubpixelMethod::kNone;
  const StereoResult ri = Run(pair.left, pair.right, o);
  CHECK(test::FractionWithin(ri.disparity, ri.valid, pair.disparity, 0.0f, 32, &density) >= 0.99);
  CHECK(density >= 0.95);
  // Invalid pixels carry no disparity and no confidence.
  for (int y = 0; y < r.valid.rows; ++y)
    for (int x = 0; x < r.valid.cols; ++x)
      if (!r.valid.at<std::uint8_t>(y, x)) {
        REQUIRE(std::isnan(r.disparity.at<float>(y, x)));
        REQUIRE(r.confidence.at<float>(y, x) == 0.0f);
      }
}

TEST_CASE("StereoMatcher: sub-pixel refinement on a slanted plane", "[stereo]") {
  const auto pair = test::PlanePair(200, 120, 8.0, 0.05, 0.02, 11);  // d from 8 to ~20.3 px
  StereoOptions o;
  o.max_disparity = 32;
  double epe[3] = {0, 0, 0};
  for (int m = 0; m < 3; ++m) {
    o.subpixel = static_cast<SubpixelMethod>(m);
    const StereoResult r = Run(pair.left, pair.right, o);
    double sum = 0;
    long n = 0;
    for (int y = 0; y < r.valid.rows; ++y)
      for (int x = 32; x < r.valid.cols; ++x)
        if (r.valid.at<std::uint8_t>(y, x)) {
          sum += std::fabs(r.disparity.at<float>(y, x) - pair.disparity.at<float>(y, x));
          ++n;
        }
    REQUIRE(n > 0.8 * r.valid.rows * (r.valid.cols - 32));
    epe[m] = sum / n;
  }
  INFO("EPE none " << epe[0] << " parabola " << epe[1] << " equiangular " << epe[2]);
  CHECK(epe[0] > 0.2);   // integer disparities on a slant: ~0.25 px mean error
  CHECK(epe[1] < epe[0]);
  CHECK(epe[2] < epe[0]);
  CHECK(epe[2] < 0.2);
}

TEST_CASE("StereoMatcher: any disparity range, negative and not a multiple of 8", "[stereo]") {
  SECTION("negative") {
    const auto pair = test::PlanePair(160, 100, -5.0, 0.0, 0.0, 21);
    StereoOptions o;
    o.min_disparity = -20;
    o.max_disparity = 12;
    const StereoResult r = Run(pair.left, pair.right, o);
    double density = 0;
    // Right-border pixels see outside the right image for negative d: skip the last 20 columns.
    cv::Mat d = r.disparity.colRange(0, 140), v = r.valid.colRange(0, 140), t = pair.disparity.colRange(0, 140);
    CHECK(test::FractionWithin(d, v, t, 0.5f, 0, &density) >= 0.99);
    CHECK(density >= 0.9);
  }
  SECTION("odd range") {
    const auto pair = test::PlanePair(160, 100, 17.0, 0.0, 0.0, 22);
    StereoOptions o;
    o.min_disparity = 3;
    o.max_disparity = 40;
    const StereoResult r = Run(pair.left, pair.right, o);
    double density = 0;
    CHECK(test::FractionWithin(r.disparity, r.valid, pair.disparity, 0.5f, 40, &density) >= 0.99);
    CHECK(density >= 0.9);
  }
}

TEST_CASE("StereoMatcher: texture-poor band and specular blob are invalid or low-confidence", "[stereo]") {
  auto pair = test::PlanePair(200, 150, 10.0, 0.0, 0.0, 31);
  // Flat band (rows 60..89) in both views.
  pair.left.rowRange(60, 90).setTo(128);
  pair.right.rowRange(60, 90).setTo(128);
  // Saturated blob in the left view only (a highlight that moves with the viewpoint), and one in
  // the right view at another place.
  cv::circle(pair.left, {140, 30}, 10, 255, cv::FILLED);
  cv::circle(pair.right, {100, 120}, 10, 255, cv::FILLED);
  StereoOptions o;
  o.max_disparity = 32;
  const StereoResult r = Run(pair.left, pair.right, o);
  long band = 0, band_ok = 0;
  for (int y = 64; y < 86; ++y)
    for (int x = 0; x < 200; ++x) {
      ++band;
      if (!r.valid.at<std::uint8_t>(y, x) || r.confidence.at<float>(y, x) < 0.1f) ++band_ok;
    }
  CHECK(band_ok >= 0.98 * band);
  long blob = 0, blob_invalid = 0;
  for (int y = 22; y <= 38; ++y)
    for (int x = 132; x <= 148; ++x) {
      if ((x - 140) * (x - 140) + (y - 30) * (y - 30) > 64) continue;
      ++blob;
      if (!r.valid.at<std::uint8_t>(y, x)) ++blob_invalid;
    }
  CHECK(blob_invalid == blob);
  // Where the right view is saturated, the left pixels that map there (x = 110 at d = 10) must
  // not be confidently wrong.
  long wrong = 0;
  for (int y = 112; y <= 128; ++y)
    for (int x = 102; x <= 118; ++x)
      if (r.valid.at<std::uint8_t>(y, x) && std::fabs(r.disparity.at<float>(y, x) - 10.f) > 1.f) ++wrong;
  CHECK(wrong <= 5);
  // The textured rest stays dense and right.
  double density = 0;
  cv::Mat d = r.disparity.rowRange(0, 20), v = r.valid.rowRange(0, 20), t = pair.disparity.rowRange(0, 20);
  CHECK(test::FractionWithin(d, v, t, 0.5f, 32, &density) >= 0.99);
  CHECK(density >= 0.9);
}

TEST_CASE("StereoMatcher: left-right check invalidates occlusions", "[stereo]") {
  // Background at d = 4, a foreground square at d = 20 pasted into both views: the strip of
  // background just left of the square in the left view is not visible in the right view.
  auto bg = test::PlanePair(200, 120, 4.0, 0.0, 0.0, 41);
  const cv::Mat fg = test::RandomTexture(200, 120, 42);
  cv::Mat truth = bg.disparity.clone();
  for (int y = 30; y < 90; ++y)
    for (int x = 100; x < 160; ++x) {
      bg.left.at<std::uint8_t>(y, x) = fg.at<std::uint8_t>(y, x);
      bg.right.at<std::uint8_t>(y, x - 20) = fg.at<std::uint8_t>(y, x);
      truth.at<float>(y, x) = 20.f;
    }
  StereoOptions o;
  o.max_disparity = 32;
  o.speckle_window = 0;
  const StereoResult with = Run(bg.left, bg.right, o);
  o.left_right_check = false;
  const StereoResult without = Run(bg.left, bg.right, o);
  // Occluded strip: left x in [84, 100) (its right match x - 4 is covered by the square).
  long n = 0, inval_with = 0, inval_without = 0;
  for (int y = 34; y < 86; ++y)
    for (int x = 86; x < 98; ++x) {
      ++n;
      inval_with += with.valid.at<std::uint8_t>(y, x) ? 0 : 1;
      inval_without += without.valid.at<std::uint8_t>(y, x) ? 0 : 1;
    }
  CHECK(inval_with >= 0.8 * n);
  CHECK(inval_without < inval_with);
  double density = 0;
  CHECK(test::FractionWithin(with.disparity, with.valid, truth, 1.0f, 32, &density) >= 0.98);
}

TEST_CASE("StereoMatcher: depth and coloured point cloud from a rig", "[stereo]") {
  const auto pair = test::PlanePair(120, 80, 10.0, 0.0, 0.0, 51);
  StereoOptions o;
  o.max_disparity = 24;
  const StereoResult r = Run(pair.left, pair.right, o);
  StereoRig rig;
  rig.left = {120, 80, 500.0, 500.0, 60.0, 40.0};
  rig.baseline = 0.05;
  auto depth = DisparityToDepth(r, rig);
  REQUIRE(depth.ok());
  long checked = 0;
  for (int y = 0; y < 80; ++y)
    for (int x = 0; x < 120; ++x) {
      const float z = depth->at<float>(y, x);
      if (r.valid.at<std::uint8_t>(y, x)) {
        REQUIRE(z == Approx(500.0 * 0.05 / r.disparity.at<float>(y, x)).epsilon(1e-5));
        ++checked;
      } else {
        REQUIRE(z == 0.0f);
      }
    }
  CHECK(checked > 0);
  // The parallel overload gives the same image, bit for bit; an empty context is an error.
  auto depth_par = DisparityToDepth(test::CpuContext(), r, rig);
  REQUIRE(depth_par.ok());
  CHECK(cv::norm(*depth, *depth_par, cv::NORM_INF) == 0.0);
  CHECK(DisparityToDepth(Context(), r, rig).status().code() == StatusCode::kInvalidArgument);
  CHECK(DisparityToDepth(test::CpuContext(), r, StereoRig{}).status().code() == StatusCode::kInvalidArgument);
  cv::Mat colour;
  cv::cvtColor(pair.left, colour, cv::COLOR_GRAY2BGR);
  colour.setTo(cv::Scalar(10, 20, 30));
  auto cloud = DisparityToPointCloud(r, rig, ImageView(colour));
  REQUIRE(cloud.ok());
  CHECK(static_cast<long>(cloud->size()) == checked);
  CHECK(cloud->Validate().ok());
  REQUIRE(cloud->has_colors());
  CHECK(cloud->colors[0].r == 30);
  CHECK(cloud->colors[0].b == 10);
  CHECK(cloud->positions[0].z() == Approx(2.5).epsilon(0.05));
  CHECK(cloud->scalars.at("confidence").size() == cloud->size());
  StereoRig bad = rig;
  bad.baseline = -1;
  CHECK(DisparityToDepth(r, bad).status().code() == StatusCode::kInvalidArgument);
  StereoRig wrong = rig;
  wrong.left.width = 100;
  CHECK_THAT(DisparityToDepth(r, wrong).status().message(), Catch::Contains("differs from the disparity size"));
  CHECK_FALSE(DisparityToPointCloud(r, rig, ImageView(colour.colRange(0, 60).clone())).ok());
}

TEST_CASE("StereoMatcher: one matcher re-used over frame sizes gives the fresh result", "[stereo]") {
  StereoOptions o;
  o.max_disparity = 32;
  auto m = StereoMatcher::Create(test::CpuContext(), o);
  REQUIRE(m.ok());
  const auto big = test::PlanePair(180, 120, 9.0, 0.01, 0.0, 61);
  const auto small = test::PlanePair(90, 60, 14.0, 0.0, 0.0, 62);
  REQUIRE(m->Compute(big.left, big.right).ok());
  auto again = m->Compute(small.left, small.right);
  REQUIRE(again.ok());
  const StereoResult fresh = Run(small.left, small.right, o);
  CHECK(cv::countNonZero(again->valid != fresh.valid) == 0);
  cv::Mat a = again->disparity.clone(), b = fresh.disparity.clone();
  cv::patchNaNs(a, -1);
  cv::patchNaNs(b, -1);
  CHECK(cv::norm(a, b, cv::NORM_INF) == 0.0);
}

TEST_CASE("StereoMatcher: Middlebury 2003 cones and teddy", "[stereo][data]") {
  const auto dir = test::DataPath("middlebury2003_cones_teddy_Q", "Middlebury stereo accuracy test");
  if (!dir) return;
  // Regression bounds: measured 17.2 % (cones) and 22.1 % (teddy) with the defaults; OpenCV
  // StereoSGBM with the baseline parameters of nrslam_stereo_eval gets 21.6 % and 24.4 %.
  const std::pair<const char*, double> scenes[] = {{"cones", 18.5}, {"teddy", 23.5}};
  for (const auto& [scene, bound] : scenes) {
    const std::string base = *dir + "/" + scene + "/";
    const cv::Mat l = cv::imread(base + "im2.png", cv::IMREAD_COLOR);
    const cv::Mat r = cv::imread(base + "im6.png", cv::IMREAD_COLOR);
    cv::Mat gt8 = cv::imread(base + "disp2.pgm", cv::IMREAD_UNCHANGED);
    REQUIRE(!l.empty());
    REQUIRE(gt8.type() == CV_8UC1);
    cv::Mat gt;
    gt8.convertTo(gt, CV_32F, 0.25);
    StereoOptions o;
    o.max_disparity = 64;
    const StereoResult res = Run(l, r, o);
    double bad2 = 0, density = 0;
    Score(res.disparity, res.valid, gt, 2.0f, &bad2, &density);
    INFO(scene << ": bad-2 " << bad2 << " %, density " << density << " %");
    CHECK(bad2 < bound);
    CHECK(density > 75.0);
  }
}

TEST_CASE("StereoMatcher: SCARED pair with GT", "[stereo][data]") {
  const auto dir = test::DataPath("scared_sttr_sample", "SCARED stereo accuracy test");
  if (!dir) return;
  const std::string name = "dataset_1_keyframe_2_frame_data000000";
  const cv::Mat l = cv::imread(*dir + "/left/" + name + ".png", cv::IMREAD_COLOR);
  const cv::Mat r = cv::imread(*dir + "/right/" + name + ".png", cv::IMREAD_COLOR);
  const cv::Mat gt = cv::imread(*dir + "/disparity/" + name + ".tiff", cv::IMREAD_UNCHANGED);
  REQUIRE(!l.empty());
  REQUIRE(gt.type() == CV_32FC1);
  REQUIRE(gt.size() == l.size());
  StereoOptions o;
  o.max_disparity = 96;
  const StereoResult res = Run(l, r, o);
  double bad2 = 0, density = 0;
  Score(res.disparity, res.valid, gt, 2.0f, &bad2, &density);
  // Measured 11.0 % with the defaults; OpenCV StereoSGBM (baseline parameters): 13.7 %.
  INFO("bad-2 " << bad2 << " %, density " << density << " %");
  CHECK(bad2 < 12.5);
  CHECK(density > 85.0);
}

TEST_CASE("StereoMatcher: Middlebury 2006 aloe, 224 disparities", "[stereo][data]") {
  const auto dir = test::DataPath("middlebury2006_aloe_opencv", "Middlebury aloe stereo accuracy test");
  if (!dir) return;
  const cv::Mat l = cv::imread(*dir + "/aloeL.jpg", cv::IMREAD_COLOR);
  const cv::Mat r = cv::imread(*dir + "/aloeR.jpg", cv::IMREAD_COLOR);
  cv::Mat gt8 = cv::imread(*dir + "/aloeGT.png", cv::IMREAD_UNCHANGED);
  REQUIRE(!l.empty());
  REQUIRE(gt8.type() == CV_8UC1);
  cv::Mat gt;
  gt8.convertTo(gt, CV_32F);
  StereoOptions o;
  o.max_disparity = 224;
  const StereoResult res = Run(l, r, o);
  double bad2 = 0, density = 0;
  Score(res.disparity, res.valid, gt, 2.0f, &bad2, &density);
  // Measured 24.0 % with the defaults; OpenCV StereoSGBM (baseline parameters): 29.8 %.
  INFO("bad-2 " << bad2 << " %, density " << density << " %");
  CHECK(bad2 < 26.0);
  CHECK(density > 72.0);
}
