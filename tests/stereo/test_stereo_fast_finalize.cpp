// The fast CPU kernel's per-row final decisions in vectors (right-view entries gathered, right
// saturation folded into them, kernels::FinalizePixel's float operations in the same order) and
// its wide checkpoint strips, against the reference kernel bit for bit: left-right tolerances 0 to
// 3 px, the check off with saturation on, several right-image highlights in the vector part of
// the rows, matches beyond both image borders, and 1 or 2 threads.
#include <catch2/catch.hpp>
#include <string>

#include <opencv2/imgproc.hpp>

#include "backends/cpu/stereo_cpu_fast.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"
#include "stereo/stereo_compare.hpp"
#include "stereo/stereo_synth.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

using test::RunStereo;
using test::StereoDifferences;

namespace {

StereoResult RunWithThreads(const cv::Mat& l, const cv::Mat& r, const StereoOptions& o, const char* kernel,
                            int threads) {
  test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", kernel);
  auto m = StereoMatcher::Create(Context::Cpu(threads), o);
  REQUIRE(m.ok());
  auto res = m->Compute(l, r);
  INFO(res.status().ToString());
  REQUIRE(res.ok());
  return std::move(res).value();
}

bool LevelRuns(const char* level, const StereoOptions& o) {
  test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", level);
  kernels::StereoParams p;
  p.p1 = o.p1;
  p.p2 = o.p2;
  return std::string(backends::cpu::ToString(backends::cpu::SelectStereoCpuKernel(p, 4))) == level;
}

}  // namespace

TEST_CASE("Fast CPU stereo kernel: vector final decisions equal the reference bit for bit", "[stereo]") {
  struct Case {
    int w, h, min_d, max_d;
    bool lr;
    int lr_max_diff, saturation, threads;
  };
  const Case cases[] = {
      {211, 44, 0, 64, true, 0, 250, 2},   {211, 44, 0, 64, true, 3, 250, 1},   {179, 36, -24, 40, true, 1, 245, 2},
      {179, 36, -24, 40, false, 1, 245, 1}, {256, 27, 4, 100, true, 2, 256, 2}, {67, 19, 0, 33, true, 1, 250, 1},
  };
  for (const Case& c : cases) {
    auto pair = test::PlanePair(c.w, c.h, c.min_d + 0.4 * (c.max_d - c.min_d), 0.06, 0.03,
                                static_cast<std::uint32_t>(c.w * 7 + c.h + c.lr_max_diff));
    // Highlights in the right image (right-saturation flags read through the matches), one in
    // the left image, and a step in disparity (left-right check failures at the occlusion).
    for (int k = 1; k <= 3; ++k) cv::circle(pair.right, {k * c.w / 4, k * c.h / 4}, 2, 255, cv::FILLED);
    cv::circle(pair.left, {c.w / 2, c.h / 2}, 2, 255, cv::FILLED);
    pair.left(cv::Rect(c.w / 3, 0, c.w / 6, c.h)).copyTo(pair.right(cv::Rect(c.w / 3 - 6, 0, c.w / 6, c.h)));
    StereoOptions o;
    o.min_disparity = c.min_d;
    o.max_disparity = c.max_d;
    o.left_right_check = c.lr;
    o.lr_max_diff = c.lr_max_diff;
    o.saturation_level = c.saturation;
    o.speckle_window = 0;
    const StereoResult ref = RunStereo(pair.left, pair.right, o, "reference");
    INFO(c.w << "x" << c.h << ", range [" << c.min_d << ", " << c.max_d << "), lr " << c.lr << " / "
              << c.lr_max_diff << ", saturation " << c.saturation << ", " << c.threads << " thread(s)");
    // Both valid and invalid pixels, so that the decisions are exercised either way (a 0 px
    // tolerance keeps only the pixels whose sub-pixel disparity is an integer).
    CHECK(ref.valid_fraction > (c.lr && c.lr_max_diff == 0 ? 0.005 : 0.2));
    CHECK(ref.valid_fraction < 0.995);
    for (const char* level : {"generic", "avx2", "avx512"}) {
      if (!LevelRuns(level, o)) continue;  // not on this CPU
      const StereoResult fast = RunWithThreads(pair.left, pair.right, o, level, c.threads);
      INFO("level " << level);
      CHECK(StereoDifferences(ref, fast) == 0);
    }
  }
}
