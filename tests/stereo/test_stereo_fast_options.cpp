// The fast CPU stereo kernel against the reference kernel, bit for bit, for the options that
// its per-row decisions (FinishRowValues: uniqueness, confidence, sub-pixel), its vector flags
// (saturation, texture gate) and the speckle filter read: odd widths, min_disparity != 0,
// sub-pixel methods, uniqueness, penalties, the left-right check and the gates switched off.
#include <catch2/catch.hpp>
#include <cmath>
#include <cstring>
#include <string>

#include <opencv2/imgproc.hpp>

#include "backends/cpu/stereo_cpu_fast.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"
#include "stereo/stereo_synth.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

StereoResult Run(const char* kernel, const cv::Mat& l, const cv::Mat& r, const StereoOptions& o) {
  test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", kernel);
  auto m = StereoMatcher::Create(test::CpuContext(), o);
  REQUIRE(m.ok());
  auto res = m->Compute(l, r);
  INFO(res.status().ToString());
  REQUIRE(res.ok());
  return std::move(res).value();
}

long Differences(const StereoResult& a, const StereoResult& b) {
  long n = 0;
  for (int y = 0; y < a.disparity.rows; ++y)
    for (int x = 0; x < a.disparity.cols; ++x) {
      const float da = a.disparity.at<float>(y, x), db = b.disparity.at<float>(y, x);
      const bool same_d = (std::isnan(da) && std::isnan(db)) || std::memcmp(&da, &db, sizeof(float)) == 0;
      const float ca = a.confidence.at<float>(y, x), cb = b.confidence.at<float>(y, x);
      if (!same_d || std::memcmp(&ca, &cb, sizeof(float)) != 0 ||
          a.valid.at<std::uint8_t>(y, x) != b.valid.at<std::uint8_t>(y, x))
        ++n;
    }
  return n;
}

}  // namespace

TEST_CASE("Fast CPU stereo kernel: options of the per-row decisions equal the reference bit for bit", "[stereo]") {
  struct Case {
    int w, h, min_d, max_d;
    SubpixelMethod sub;
    int uniqueness, p1, p2, gamma;
    bool lr;
    int saturation;
    double texture;
    int speckle;
  };
  const Case cases[] = {
      {203, 61, -7, 121, SubpixelMethod::kEquiangular, 5, 10, 120, 24, true, 250, 0.25, 100},
      {131, 47, 5, 69, SubpixelMethod::kParabola, 15, 8, 100, 0, true, 256, 0.0, 30},
      {97, 33, 0, 48, SubpixelMethod::kNone, 0, 12, 150, 40, false, 200, 2.0, 0},
      {150, 40, -30, 34, SubpixelMethod::kEquiangular, 30, 20, 140, 24, true, 250, 0.5, 60},
      {65, 71, 1, 64, SubpixelMethod::kParabola, 5, 10, 120, 24, true, 240, 0.25, 100},
  };
  for (const Case& c : cases) {
    auto pair = test::PlanePair(c.w, c.h, c.min_d + 0.3 * (c.max_d - c.min_d), 0.04, 0.02,
                                static_cast<std::uint32_t>(c.w * 13 + c.h));
    // A flat band (texture gate), a highlight on each image (saturation) and a step.
    pair.left.rowRange(c.h / 3, c.h / 3 + 4).setTo(90);
    pair.right.rowRange(c.h / 3, c.h / 3 + 4).setTo(90);
    cv::circle(pair.left, {c.w / 4, c.h / 5}, 4, 252, cv::FILLED);
    cv::circle(pair.right, {c.w / 2, 2 * c.h / 3}, 3, 255, cv::FILLED);
    StereoOptions o;
    o.min_disparity = c.min_d;
    o.max_disparity = c.max_d;
    o.subpixel = c.sub;
    o.uniqueness_ratio = c.uniqueness;
    o.p1 = c.p1;
    o.p2 = c.p2;
    o.p2_edge_gamma = c.gamma;
    o.left_right_check = c.lr;
    o.saturation_level = c.saturation;
    o.min_texture = c.texture;
    o.speckle_window = c.speckle;
    const StereoResult ref = Run("reference", pair.left, pair.right, o);
    for (const char* level : {"generic", "avx2", "avx512"}) {
      test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", level);
      kernels::StereoParams p;
      p.p1 = o.p1;
      p.p2 = o.p2;
      const auto k = backends::cpu::SelectStereoCpuKernel(p, 4);
      if (std::string(backends::cpu::ToString(k)) != level) continue;  // not on this CPU
      const StereoResult fast = Run(level, pair.left, pair.right, o);
      INFO("level " << level << ", " << c.w << "x" << c.h << ", range [" << c.min_d << ", " << c.max_d << ")");
      CHECK(Differences(ref, fast) == 0);
      CHECK(ref.valid_fraction > 0.2);
    }
  }
}
