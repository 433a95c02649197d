// Running a CPU StereoMatcher (optionally with a forced NRSLAM_STEREO_CPU_KERNEL) and comparing two
// results bit for bit, for the CPU stereo tests.
#pragma once

#include <catch2/catch.hpp>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <optional>

#include "nrslam/stereo/stereo_matcher.hpp"
#include "support/test_support.hpp"

namespace nrslam::test {

// Computes with a 2-thread CPU context; `kernel` (when not null) is set as
// NRSLAM_STEREO_CPU_KERNEL for the call ("" selects automatically).
inline StereoResult RunStereo(const cv::Mat& l, const cv::Mat& r, const StereoOptions& o,
                              const char* kernel = nullptr) {
  std::optional<ScopedEnv> env;
  if (kernel != nullptr) env.emplace("NRSLAM_STEREO_CPU_KERNEL", kernel);
  auto m = StereoMatcher::Create(CpuContext(), o);
  REQUIRE(m.ok());
  auto res = m->Compute(l, r);
  INFO(res.status().ToString());
  REQUIRE(res.ok());
  return std::move(res).value();
}

// Counts pixels whose disparity (NaN equal to NaN), validity or confidence differ in any bit.
inline long StereoDifferences(const StereoResult& a, const StereoResult& b) {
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

}  // namespace nrslam::test
