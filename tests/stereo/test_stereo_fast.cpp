// The fast CPU stereo kernel (8-bit path costs, AVX2 / AVX-512 / generic vectors) against the
// reference kernel: bit-identical disparity, validity and confidence on every level this CPU
// runs, for ranges and sizes that exercise the padding lanes, the image-border masks, the scalar
// census tail and a last block of fewer rows; kernel selection; result images re-used only
// when the caller released them.
#include <catch2/catch.hpp>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <optional>
#include <string>

#include <opencv2/imgproc.hpp>

#include "backends/cpu/stereo_cpu_fast.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"
#include "stereo/stereo_compare.hpp"
#include "stereo/stereo_synth.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using backends::cpu::StereoCpuKernel;
using test::RunStereo;
using test::StereoDifferences;

namespace {

kernels::StereoParams Params(const StereoOptions& o) {
  kernels::StereoParams p;
  p.p1 = o.p1;
  p.p2 = o.p2;
  p.min_disp = o.min_disparity;
  p.num_disp = o.max_disparity - o.min_disparity;
  return p;
}

}  // namespace

TEST_CASE("Fast CPU stereo kernel: every level equals the reference bit for bit", "[stereo]") {
  struct Case {
    int w, h, min_d, max_d, gamma;
    double a, bx;
  };
  // Widths not multiples of 16/32/64 (scalar census tail), heights not multiples of the block
  // rows, ranges with padding lanes, a negative minimum, and one range of 224.
  const Case cases[] = {{101, 37, 0, 32, 24, 9.0, 0.05},   {160, 64, -5, 27, 24, 6.0, 0.0},
                        {130, 41, 3, 100, 0, 40.0, 0.1},  {240, 24, 0, 224, 24, 60.0, 0.2},
                        {96, 50, 0, 64, 24, 12.0, -0.05}, {77, 9, -20, 13, 24, -4.0, 0.02},
                        {40, 5, 0, 40, 24, 6.0, 0.0},     {24, 30, 2, 18, 24, 5.0, 0.05},
                        {24, 12, -20, 20, 24, 3.0, 0.0}};  // more disparities than columns
  const char* levels[] = {"generic", "avx2", "avx512"};
  for (const Case& c : cases) {
    auto pair = test::PlanePair(c.w, c.h, c.a, c.bx, 0.03, static_cast<std::uint32_t>(c.w * 31 + c.h));
    // A flat band and a highlight, so that the flags and invalid pixels are exercised too.
    pair.left.rowRange(c.h / 2, c.h / 2 + 3).setTo(128);
    pair.right.rowRange(c.h / 2, c.h / 2 + 3).setTo(128);
    cv::circle(pair.left, {c.w / 3, c.h / 4}, 3, 255, cv::FILLED);
    StereoOptions o;
    o.min_disparity = c.min_d;
    o.max_disparity = c.max_d;
    o.p2_edge_gamma = c.gamma;
    o.speckle_window = 0;  // compare the kernels themselves (the speckle filter is shared)
    const StereoResult ref = RunStereo(pair.left, pair.right, o, "reference");
    for (const char* level : levels) {
      test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", level);
      const StereoCpuKernel k = backends::cpu::SelectStereoCpuKernel(Params(o), 4);
      if (std::string(backends::cpu::ToString(k)) != level) {
        WARN("level " << level << " is not supported by this CPU: not compared");
        continue;
      }
      const StereoResult fast = RunStereo(pair.left, pair.right, o, level);
      INFO("level " << level << ", " << c.w << "x" << c.h << ", range [" << c.min_d << ", " << c.max_d << ")");
      CHECK(StereoDifferences(ref, fast) == 0);
      CHECK(ref.valid_fraction > (c.w < 64 ? 0.0 : 0.3));
    }
  }
}

TEST_CASE("Fast CPU stereo kernel: selection and the reference fallback", "[stereo]") {
  StereoOptions o;
  {
    test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", "reference");
    CHECK(backends::cpu::SelectStereoCpuKernel(Params(o), 4) == StereoCpuKernel::kReference);
  }
  {
    test::ScopedEnv env("NRSLAM_STEREO_CPU_KERNEL", "generic");
    CHECK(backends::cpu::SelectStereoCpuKernel(Params(o), 4) == StereoCpuKernel::kGeneric);
    // 8 paths and penalties beyond 8-bit path costs run the reference kernel.
    CHECK(backends::cpu::SelectStereoCpuKernel(Params(o), 8) == StereoCpuKernel::kReference);
    StereoOptions big = o;
    big.p2 = 200;  // 10 + 200 + 62 >= 255
    CHECK(backends::cpu::SelectStereoCpuKernel(Params(big), 4) == StereoCpuKernel::kReference);
    big.p2 = 182;  // 10 + 182 + 62 = 254: still exact in 8 bits
    CHECK(backends::cpu::SelectStereoCpuKernel(Params(big), 4) == StereoCpuKernel::kGeneric);
  }
  CHECK(backends::cpu::StereoCpuKernelSupported(StereoCpuKernel::kGeneric));
  CHECK(backends::cpu::StereoCpuKernelSupported(StereoCpuKernel::kReference));
  // The largest exact penalties give the same result on the fast and the reference kernel.
  const auto pair = test::PlanePair(120, 40, 10.0, 0.05, 0.0, 5);
  StereoOptions edge;
  edge.max_disparity = 48;
  edge.p1 = 30;
  edge.p2 = 162;  // 30 + 162 + 62 = 254
  edge.speckle_window = 0;
  const StereoResult ref = RunStereo(pair.left, pair.right, edge, "reference");
  const StereoResult fast = RunStereo(pair.left, pair.right, edge, "");  // auto
  CHECK(StereoDifferences(ref, fast) == 0);
}

TEST_CASE("StereoMatcher: result images are re-used only after the caller released them", "[stereo]") {
  const auto a = test::PlanePair(120, 40, 10.0, 0.0, 0.0, 3);
  const auto b = test::PlanePair(120, 40, 20.0, 0.0, 0.0, 4);
  StereoOptions o;
  o.max_disparity = 48;
  auto m = StereoMatcher::Create(test::CpuContext(), o);
  REQUIRE(m.ok());
  StereoResult r1 = m->Compute(a.left, a.right).value();
  const cv::Mat keep = r1.disparity.clone();
  StereoResult r2 = m->Compute(b.left, b.right).value();  // r1 still held: must not be written
  StereoResult r3 = m->Compute(b.left, b.right).value();  // r1 and r2 held
  CHECK(std::memcmp(r1.disparity.data, keep.data, keep.total() * keep.elemSize()) == 0);
  CHECK(r1.disparity.data != r2.disparity.data);
  CHECK(r3.disparity.data != r1.disparity.data);
  CHECK(r3.disparity.data != r2.disparity.data);
  r1 = StereoResult{};  // released
  StereoResult r4 = m->Compute(a.left, a.right).value();
  CHECK(r4.valid.data != r2.valid.data);
  CHECK(r4.valid.data != r3.valid.data);
  CHECK(test::FractionWithin(r4.disparity, r4.valid, a.disparity, 0.5f, 48) >= 0.99);
}
