#include <catch2/catch.hpp>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "io/io_test_util.hpp"
#include "nrslam/io/visualize.hpp"

using namespace nrslam;

namespace {
cv::Vec3b Turbo(int g) {
  cv::Mat one(1, 1, CV_8UC1, cv::Scalar(g)), out;
  cv::applyColorMap(one, out, cv::COLORMAP_TURBO);
  return out.at<cv::Vec3b>(0, 0);
}
// Where the rendered PNGs go: NRSLAM_TEST_OUTPUT_DIR when set (to look at them), else a temp dir.
std::string OutDir(const test::TempDir& tmp) {
  const char* e = std::getenv("NRSLAM_TEST_OUTPUT_DIR");
  if (e && *e) {
    std::filesystem::create_directories(e);
    return e;
  }
  return tmp.str();
}
}  // namespace

TEST_CASE("ColorizeWithBar maps values, clamps, and marks invalid pixels", "[io][visualize]") {
  cv::Mat v(4, 5, CV_32FC1, cv::Scalar(0.5f));
  v.at<float>(0, 0) = 1.f;       // vmin
  v.at<float>(0, 1) = 3.f;       // vmax
  v.at<float>(0, 2) = -10.f;     // clamped to vmin
  v.at<float>(0, 3) = 99.f;      // clamped to vmax
  v.at<float>(1, 0) = NAN;       // invalid
  v.at<float>(1, 1) = INFINITY;  // invalid
  v.at<float>(1, 2) = 0.f;       // invalid only with zero_is_invalid
  v.at<float>(1, 3) = 2.f;       // middle
  io::ColorBarOptions opt;
  auto img = io::ColorizeWithBar(v, 1.f, 3.f, "test [m]", opt);
  REQUIRE(img.ok());
  REQUIRE(img->type() == CV_8UC3);
  REQUIRE(img->cols > 5);
  REQUIRE(img->rows > 4);
  // The map sits below the title strip: find its first row (vmin then vmax in columns 0 and 1).
  int y0 = -1;
  for (int y = 0; y < img->rows; ++y)
    if (img->at<cv::Vec3b>(y, 0) == Turbo(0) && img->at<cv::Vec3b>(y, 1) == Turbo(255)) {
      y0 = y;
      break;
    }
  REQUIRE(y0 > 0);
  auto px = [&](int r, int c) { return img->at<cv::Vec3b>(y0 + r, c); };
  REQUIRE(px(0, 2) == Turbo(0));
  REQUIRE(px(0, 3) == Turbo(255));
  REQUIRE(px(1, 0) == cv::Vec3b(255, 255, 255));
  REQUIRE(px(1, 1) == cv::Vec3b(255, 255, 255));
  REQUIRE(px(1, 2) == Turbo(0));  // 0 is a value here (clamped to vmin)
  REQUIRE(px(1, 3) == Turbo(128));

  opt.zero_is_invalid = true;
  opt.invalid_color = Rgb8{255, 0, 255};
  auto img2 = io::ColorizeWithBar(v, 1.f, 3.f, "test", opt);
  REQUIRE(img2.ok());
  REQUIRE(img2->at<cv::Vec3b>(y0 + 1, 2) == cv::Vec3b(255, 0, 255));
}

TEST_CASE("ColorizeWithBar and WritePng bad inputs", "[io][visualize]") {
  cv::Mat v(4, 4, CV_32FC1, cv::Scalar(1.f));
  REQUIRE(io::ColorizeWithBar(cv::Mat(), 0, 1, "x").status().code() == StatusCode::kInvalidArgument);
  REQUIRE(io::ColorizeWithBar(cv::Mat(4, 4, CV_32FC3), 0, 1, "x").status().code() == StatusCode::kInvalidArgument);
  REQUIRE_THAT(io::ColorizeWithBar(v, 1, 1, "x").status().message(), Catch::Contains("vmin < vmax"));
  REQUIRE(io::ColorizeWithBar(v, 0, NAN, "x").status().code() == StatusCode::kInvalidArgument);
  io::ColorBarOptions opt;
  opt.num_labels = 1;
  REQUIRE_THAT(io::ColorizeWithBar(v, 0, 1, "x", opt).status().message(), Catch::Contains("num_labels"));
  REQUIRE(io::WritePng("/nonexistent_dir/x.png", cv::Mat(2, 2, CV_8UC3)).code() == StatusCode::kIoError);
  REQUIRE(io::WritePng("/tmp/x.png", cv::Mat(2, 2, CV_32FC1)).code() == StatusCode::kInvalidArgument);
  cv::Mat all_nan(3, 3, CV_32FC1, cv::Scalar(NAN));
  REQUIRE(io::ValueRange(all_nan).status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("ValueRange gives robust percentiles of valid pixels", "[io][visualize]") {
  cv::Mat v(10, 10, CV_32FC1);
  for (int i = 0; i < 100; ++i) v.at<float>(i / 10, i % 10) = static_cast<float>(i);
  v.at<float>(0, 0) = 0.f;
  v.at<float>(0, 1) = NAN;
  auto r = io::ValueRange(v, true, 0, 100);
  REQUIRE(r.ok());
  REQUIRE(r->first == 2.f);
  REQUIRE(r->second == 99.f);
}

TEST_CASE("depth, disparity and error maps render to PNG", "[io][visualize]") {
  test::TempDir tmp("vis");
  const std::string out = OutDir(tmp);
  const int W = 320, H = 240;
  cv::Mat depth(H, W, CV_32FC1), disp(H, W, CV_32FC1), err(H, W, CV_32FC1);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const float z = 0.08f + 0.02f * std::sin(x / 30.f) * std::cos(y / 25.f);  // metres
      depth.at<float>(y, x) = (x - 200) * (x - 200) + (y - 80) * (y - 80) < 400 ? 0.f : z;
      disp.at<float>(y, x) = depth.at<float>(y, x) > 0 ? 500.f * 0.0045f / depth.at<float>(y, x) : 0.f;
      err.at<float>(y, x) = std::abs(std::sin(x * y / 3000.f)) * 2.f;  // mm
    }
  err.at<float>(10, 10) = NAN;
  cv::Mat depth_mm = depth * 1000.f;
  io::ColorBarOptions o;
  o.zero_is_invalid = true;
  auto d = io::ColorizeWithBar(depth_mm, 60.f, 100.f, "depth [mm]", o);
  REQUIRE(d.ok());
  REQUIRE(io::WritePng(out + "/vis_depth.png", *d).ok());
  auto range = io::ValueRange(disp, true);
  REQUIRE(range.ok());
  o.colormap = io::Colormap::kViridis;
  auto p = io::ColorizeWithBar(disp, range->first, range->second, "disparity [px]", o);
  REQUIRE(p.ok());
  REQUIRE(io::WritePng(out + "/vis_disparity.png", *p).ok());
  io::ColorBarOptions e;
  e.colormap = io::Colormap::kInferno;
  e.invalid_color = Rgb8{0, 255, 0};
  auto m = io::ColorizeWithBar(err, 0.f, 2.f, "abs error [mm]", e);
  REQUIRE(m.ok());
  REQUIRE(io::WritePng(out + "/vis_error.png", *m).ok());
  for (const char* f : {"/vis_depth.png", "/vis_disparity.png", "/vis_error.png"}) {
    const cv::Mat back = cv::imread(out + f, cv::IMREAD_COLOR);
    REQUIRE(back.cols >= W);
    REQUIRE(back.rows >= H);
  }
}
