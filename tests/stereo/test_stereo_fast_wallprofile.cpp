// NRSLAM_STEREO_PROFILE=wall (per-phase, per-thread wall times of the fast CPU stereo kernel and
// the host steps, on stderr) runs the normal block schedule with clock reads added: the results
// must stay those of the reference kernel bit for bit, on every level this CPU runs, for widths
// with and without vector tails and heights with a short last block.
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

TEST_CASE("Fast CPU stereo kernel: the wall-time profile keeps the results bit for bit", "[stereo]") {
  struct Case {
    int w, h, min_d, max_d;
  };
  const Case cases[] = {{136, 29, 0, 64}, {199, 21, -3, 125}, {57, 17, 0, 40}};
  const char* levels[] = {"generic", "avx2", "avx512"};
  for (const Case& c : cases) {
    auto pair = test::PlanePair(c.w, c.h, 0.4 * c.max_d, 0.05, 0.03, static_cast<std::uint32_t>(c.w * 7 + c.h));
    cv::circle(pair.left, {c.w / 2, c.h / 2}, 3, 255, cv::FILLED);
    StereoOptions o;
    o.min_disparity = c.min_d;
    o.max_disparity = c.max_d;
    const StereoResult ref = RunStereo(pair.left, pair.right, o, "reference");
    test::ScopedEnv penv("NRSLAM_STEREO_PROFILE", "wall");
    for (const char* level : levels) {
      INFO("level " << level << ", " << c.w << "x" << c.h);
      CHECK(StereoDifferences(ref, RunStereo(pair.left, pair.right, o, level)) == 0);
    }
  }
}
