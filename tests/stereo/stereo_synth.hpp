// Synthetic rectified stereo pairs with known disparity for the stereo tests (host and CUDA).
#pragma once

#include <cmath>
#include <cstdint>
#include <random>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

namespace nrslam::test {

// Random texture: uniform noise blurred with a Gaussian (sigma_px), stretched to 10..240.
inline cv::Mat RandomTexture(int w, int h, std::uint32_t seed, double sigma_px = 1.0) {
  cv::Mat noise(h, w, CV_32FC1);
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.f, 1.f);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) noise.at<float>(y, x) = u(rng);
  cv::Mat blurred;
  cv::GaussianBlur(noise, blurred, cv::Size(0, 0), sigma_px);
  double mn, mx;
  cv::minMaxLoc(blurred, &mn, &mx);
  cv::Mat out;
  blurred.convertTo(out, CV_8UC1, 230.0 / (mx - mn), 10.0 - mn * 230.0 / (mx - mn));
  return out;
}

// Samples row y of `img` at real x with linear interpolation (clamped).
inline float SampleRow(const cv::Mat& img, int y, double x) {
  x = std::clamp(x, 0.0, static_cast<double>(img.cols - 1));
  const int x0 = static_cast<int>(std::floor(x));
  const int x1 = std::min(x0 + 1, img.cols - 1);
  const double t = x - x0;
  return static_cast<float>((1 - t) * img.at<std::uint8_t>(y, x0) + t * img.at<std::uint8_t>(y, x1));
}

struct SyntheticPair {
  cv::Mat left, right;  // CV_8UC1
  cv::Mat disparity;    // CV_32FC1, true left-view disparity
};

// A slanted plane d(x, y) = a + bx * x + by * y seen by a rectified pair: right(xr) = left(x)
// with xr = x - d(x, y), inverted exactly per row.
inline SyntheticPair PlanePair(int w, int h, double a, double bx, double by, std::uint32_t seed) {
  SyntheticPair s;
  s.left = RandomTexture(w, h, seed);
  s.right.create(h, w, CV_8UC1);
  s.disparity.create(h, w, CV_32FC1);
  for (int y = 0; y < h; ++y) {
    const double ay = a + by * y;
    for (int x = 0; x < w; ++x) s.disparity.at<float>(y, x) = static_cast<float>(ay + bx * x);
    for (int xr = 0; xr < w; ++xr) {
      const double xl = (xr + ay) / (1.0 - bx);
      s.right.at<std::uint8_t>(y, xr) = cv::saturate_cast<std::uint8_t>(SampleRow(s.left, y, xl));
    }
  }
  return s;
}

// Share of pixels (x >= x_min) valid in `valid` and within tol of the truth.
inline double FractionWithin(const cv::Mat& disp, const cv::Mat& valid, const cv::Mat& truth, float tol, int x_min,
                             double* density = nullptr) {
  long n = 0, good = 0, nvalid = 0;
  for (int y = 0; y < disp.rows; ++y)
    for (int x = x_min; x < disp.cols; ++x) {
      ++n;
      if (!valid.at<std::uint8_t>(y, x)) continue;
      ++nvalid;
      if (std::fabs(disp.at<float>(y, x) - truth.at<float>(y, x)) <= tol) ++good;
    }
  if (density) *density = n ? static_cast<double>(nvalid) / n : 0;
  return nvalid ? static_cast<double>(good) / nvalid : 0;
}

}  // namespace nrslam::test
