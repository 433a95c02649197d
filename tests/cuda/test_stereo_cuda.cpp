// CUDA stereo matcher against the CPU oracle: >= 99 % of the pixels valid on both backends agree
// within 1 px, and the validity masks agree on >= 99 % of the pixels (the contract); the
// backends run the same integer algorithm, so in fact >= 99.9 % of the masks and disparities must
// be identical. Synthetic random-texture pairs (8- and 16-bit path costs, speckle filter on and
// off) and the shared real pairs (skipped when the data is absent).
#include <catch2/catch.hpp>
#include <cmath>

#include <opencv2/imgcodecs.hpp>

#include "nrslam/stereo/stereo_matcher.hpp"
#include "stereo/stereo_synth.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

void CompareBackends(const cv::Mat& l, const cv::Mat& r, const StereoOptions& o, const std::string& what) {
  auto cpu = StereoMatcher::Create(test::CpuContext(), o);
  auto gpu = StereoMatcher::Create(test::CudaContext(), o);
  REQUIRE(cpu.ok());
  REQUIRE(gpu.ok());
  auto a = cpu->Compute(l, r);
  auto b = gpu->Compute(l, r);
  INFO(what << ": " << a.status().ToString() << " / " << b.status().ToString());
  REQUIRE(a.ok());
  REQUIRE(b.ok());
  CHECK(a->backend == BackendKind::kCpu);
  CHECK(b->backend == BackendKind::kCuda);
  long both = 0, agree = 0, same_mask = 0, identical = 0;
  const long n = static_cast<long>(l.rows) * l.cols;
  for (int y = 0; y < l.rows; ++y)
    for (int x = 0; x < l.cols; ++x) {
      const bool va = a->valid.at<std::uint8_t>(y, x) != 0, vb = b->valid.at<std::uint8_t>(y, x) != 0;
      same_mask += va == vb;
      if (!va || !vb) continue;
      ++both;
      const float d = std::fabs(a->disparity.at<float>(y, x) - b->disparity.at<float>(y, x));
      agree += d <= 1.0f;
      identical += d == 0.0f && a->confidence.at<float>(y, x) == b->confidence.at<float>(y, x);
    }
  INFO(what << ": valid on both " << both << ", agree " << agree << ", identical " << identical << ", same mask "
            << same_mask << " / " << n << "; valid fraction cpu " << a->valid_fraction << ", cuda " << b->valid_fraction);
  REQUIRE(both > 0);
  CHECK(static_cast<double>(agree) / both >= 0.99);
  CHECK(static_cast<double>(same_mask) / n >= 0.99);
  CHECK(static_cast<double>(identical) / both >= 0.999);
  CHECK(static_cast<double>(same_mask) / n >= 0.999);
}

}  // namespace

TEST_CASE("CUDA stereo matches the CPU on random-texture pairs", "[cuda][stereo]") {
  const auto pair = test::PlanePair(320, 240, 20.0, 0.04, 0.02, 5);
  for (int paths : {4, 8}) {
    StereoOptions o;
    o.max_disparity = 64;
    o.num_paths = paths;
    CompareBackends(pair.left, pair.right, o, "plane, " + std::to_string(paths) + " paths");
  }
  StereoOptions wide_p2;
  wide_p2.max_disparity = 64;
  wide_p2.p2 = 400;  // path costs beyond 8 bits: the 16-bit path volumes
  CompareBackends(pair.left, pair.right, wide_p2, "p2 = 400");
  wide_p2.num_paths = 8;
  CompareBackends(pair.left, pair.right, wide_p2, "p2 = 400, 8 paths");
  StereoOptions no_speckle = StereoOptions::Fast();
  no_speckle.max_disparity = 64;
  CompareBackends(pair.left, pair.right, no_speckle, "no speckle filter");
  StereoOptions big_speckle;
  big_speckle.max_disparity = 64;
  big_speckle.speckle_window = 2000;
  big_speckle.speckle_range = 0.5f;
  big_speckle.p2_edge_gamma = 0;
  CompareBackends(pair.left, pair.right, big_speckle, "speckle window 2000, range 0.5");
  StereoOptions odd;
  odd.min_disparity = -7;
  odd.max_disparity = 50;  // 57 disparities: two per lane, partly padded
  CompareBackends(pair.left, pair.right, odd, "range [-7, 50)");
  StereoOptions wide;
  wide.max_disparity = 200;  // seven per lane
  const auto big = test::PlanePair(400, 200, 120.0, 0.0, 0.0, 6);
  CompareBackends(big.left, big.right, wide, "range [0, 200)");
  odd.min_disparity = 0;
  odd.max_disparity = 16;  // one per lane
  const auto small = test::PlanePair(160, 90, 6.0, 0.0, 0.0, 8);
  CompareBackends(small.left, small.right, odd, "range [0, 16)");
}

TEST_CASE("CUDA stereo: bad inputs and an explicit backend report", "[cuda][stereo]") {
  auto gpu = StereoMatcher::Create(test::CudaContext(), {});
  REQUIRE(gpu.ok());
  CHECK(gpu->Compute(cv::Mat(), cv::Mat()).status().code() == StatusCode::kInvalidArgument);
  const cv::Mat a = test::RandomTexture(100, 50, 1);
  CHECK(gpu->Compute(a, a).status().code() == StatusCode::kInvalidArgument);  // 128 > width 100
}

TEST_CASE("CUDA stereo matches the CPU on the shared pairs", "[cuda][stereo][data]") {
  if (const auto dir = test::DataPath("middlebury2003_cones_teddy_Q", "CUDA/CPU stereo comparison (Middlebury)")) {
    for (const char* scene : {"cones", "teddy"}) {
      const cv::Mat l = cv::imread(*dir + "/" + scene + "/im2.png", cv::IMREAD_COLOR);
      const cv::Mat r = cv::imread(*dir + "/" + scene + "/im6.png", cv::IMREAD_COLOR);
      REQUIRE(!l.empty());
      StereoOptions o;
      o.max_disparity = 64;
      CompareBackends(l, r, o, scene);
    }
  }
  if (const auto dir = test::DataPath("middlebury2006_aloe_opencv", "CUDA/CPU stereo comparison (aloe)")) {
    const cv::Mat l = cv::imread(*dir + "/aloeL.jpg", cv::IMREAD_COLOR);
    const cv::Mat r = cv::imread(*dir + "/aloeR.jpg", cv::IMREAD_COLOR);
    REQUIRE(!l.empty());
    StereoOptions o;
    o.max_disparity = 224;
    CompareBackends(l, r, o, "aloe");
  }
  if (const auto dir = test::DataPath("scared_sttr_sample", "CUDA/CPU stereo comparison (SCARED)")) {
    const std::string name = "dataset_1_keyframe_2_frame_data000000.png";
    const cv::Mat l = cv::imread(*dir + "/left/" + name, cv::IMREAD_COLOR);
    const cv::Mat r = cv::imread(*dir + "/right/" + name, cv::IMREAD_COLOR);
    REQUIRE(!l.empty());
    StereoOptions o;
    o.max_disparity = 128;
    CompareBackends(l, r, o, "SCARED");
  }
}
