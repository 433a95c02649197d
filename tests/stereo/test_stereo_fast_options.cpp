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
#include "stereo/stereo_compare.hpp"
#include "stereo/stereo_synth.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

using test::RunStereo;
using test::StereoDifferences;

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
    const StereoResult ref = RunStereo(pair.left, pair.right, o, "reference");
    for (const char* level : {"generic", "avx2", "avx512"}) {
      test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", level);
      kernels::StereoParams p;
      p.p1 = o.p1;
      p.p2 = o.p2;
      const auto k = backends::cpu::SelectStereoCpuKernel(p, 4);
      if (std::string(backends::cpu::ToString(k)) != level) continue;  // not on this CPU
      const StereoResult fast = RunStereo(pair.left, pair.right, o, level);
      INFO("level " << level << ", " << c.w << "x" << c.h << ", range [" << c.min_d << ", " << c.max_d << ")");
      CHECK(StereoDifferences(ref, fast) == 0);
      CHECK(ref.valid_fraction > 0.2);
    }
  }
}
