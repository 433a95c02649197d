#include "sim/texture.hpp"

#include <algorithm>
#include <cmath>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "sim/heightfield.hpp"

namespace nrslam::sim::detail {

cv::Mat SmoothNoise(int rows, int cols, double feature_px, std::uint64_t seed) {
  const int gr = std::max(2, static_cast<int>(rows / feature_px) + 2);
  const int gc = std::max(2, static_cast<int>(cols / feature_px) + 2);
  cv::Mat grid(gr, gc, CV_32F);
  for (int r = 0; r < gr; ++r)
    for (int c = 0; c < gc; ++c)
      grid.at<float>(r, c) = static_cast<float>(2.0 * Uniform01(Hash64(seed, 0x7e47ULL, r, c)) - 1.0);
  cv::Mat out;
  cv::resize(grid, out, cv::Size(cols, rows), 0, 0, cv::INTER_CUBIC);
  return out;
}

namespace {

struct Rng {
  std::uint64_t seed, counter = 0;
  double Uniform() { return Uniform01(Hash64(seed, 0xbe55e1ULL, counter++, 0)); }
  double Range(double a, double b) { return a + (b - a) * Uniform(); }
};

// One vessel and its branches, drawn into `mask` (texel units).
void DrawVessel(cv::Mat& mask, Rng& rng, cv::Point2d p, double angle, double width, double px_per_mm, int depth) {
  const double step = 0.6 * px_per_mm;
  const int steps = static_cast<int>(rng.Range(12, 40));
  for (int s = 0; s < steps && width > 0.6; ++s) {
    angle += rng.Range(-0.35, 0.35);
    const cv::Point2d q = p + step * cv::Point2d(std::cos(angle), std::sin(angle));
    cv::line(mask, cv::Point(static_cast<int>(p.x * 16), static_cast<int>(p.y * 16)),
             cv::Point(static_cast<int>(q.x * 16), static_cast<int>(q.y * 16)), cv::Scalar(1.0),
             std::max(1, static_cast<int>(std::lround(width))), cv::LINE_AA, 4);
    p = q;
    width *= 0.985;
    if (depth < 5 && rng.Uniform() < 0.10) {
      const double side = rng.Uniform() < 0.5 ? -1.0 : 1.0;
      DrawVessel(mask, rng, p, angle + side * rng.Range(0.4, 1.1), width * 0.65, px_per_mm, depth + 1);
    }
    if (q.x < -20 || q.y < -20 || q.x > mask.cols + 20 || q.y > mask.rows + 20) break;
  }
}

}  // namespace

cv::Mat TissueAlbedo(int rows, int cols, double texel, std::uint64_t seed) {
  const double px_per_mm = 0.001 / texel;
  const cv::Mat n1 = SmoothNoise(rows, cols, 25.0 * px_per_mm, seed * 7 + 1);
  const cv::Mat n2 = SmoothNoise(rows, cols, 6.0 * px_per_mm, seed * 7 + 2);
  const cv::Mat n3 = SmoothNoise(rows, cols, 1.5 * px_per_mm, seed * 7 + 3);
  const cv::Mat n4 = SmoothNoise(rows, cols, 0.35 * px_per_mm, seed * 7 + 4);
  const cv::Mat fat = SmoothNoise(rows, cols, 12.0 * px_per_mm, seed * 7 + 5);

  cv::Mat vessels = cv::Mat::zeros(rows, cols, CV_32F);
  Rng rng{seed * 7 + 6};
  const int roots = 7;
  for (int i = 0; i < roots; ++i) {
    // Roots on the border, heading inwards.
    const int edge = i % 4;
    cv::Point2d p;
    double angle;
    if (edge == 0) { p = {rng.Range(0, cols), 0}; angle = 1.5708; }
    else if (edge == 1) { p = {cols - 1.0, rng.Range(0, rows)}; angle = 3.1416; }
    else if (edge == 2) { p = {rng.Range(0, cols), rows - 1.0}; angle = -1.5708; }
    else { p = {0, rng.Range(0, rows)}; angle = 0; }
    angle += rng.Range(-0.5, 0.5);
    DrawVessel(vessels, rng, p, angle, rng.Range(0.45, 0.8) * px_per_mm, px_per_mm, 0);
  }
  cv::GaussianBlur(vessels, vessels, cv::Size(0, 0), 0.08 * px_per_mm);
  cv::Mat halo;
  cv::GaussianBlur(vessels, halo, cv::Size(0, 0), 0.6 * px_per_mm);

  cv::Mat albedo(rows, cols, CV_32FC3);
  const cv::Vec3f base(0.30f, 0.32f, 0.74f);     // BGR pink-red
  const cv::Vec3f fat_col(0.42f, 0.70f, 0.88f);  // yellowish
  const cv::Vec3f vessel_col(0.22f, 0.08f, 0.40f);
  for (int r = 0; r < rows; ++r) {
    for (int c = 0; c < cols; ++c) {
      const float lum = 1.0f + 0.18f * n1.at<float>(r, c) + 0.10f * n2.at<float>(r, c) + 0.08f * n3.at<float>(r, c) +
                        0.07f * n4.at<float>(r, c);
      const float f = std::clamp((fat.at<float>(r, c) - 0.5f) * 2.5f, 0.0f, 0.6f);
      cv::Vec3f col = (1.0f - f) * base + f * fat_col;
      col *= lum;
      col[1] *= 1.0f - 0.15f * halo.at<float>(r, c);  // reddish halo around vessels
      const float v = std::clamp(vessels.at<float>(r, c) * 0.9f, 0.0f, 0.9f);
      col = (1.0f - v) * col + v * vessel_col;
      for (int k = 0; k < 3; ++k) col[k] = std::clamp(col[k], 0.0f, 1.0f);
      albedo.at<cv::Vec3f>(r, c) = col;
    }
  }
  return albedo;
}

Expected<cv::Mat> AlbedoFromFile(const std::string& path, int rows, int cols) {
  cv::Mat img = cv::imread(path, cv::IMREAD_COLOR);
  if (img.empty()) return IoError("texture file '" + path + "': missing or not an image OpenCV can read");
  cv::Mat f;
  img.convertTo(f, CV_32FC3, 1.0 / 255.0);
  cv::Mat out;
  cv::resize(f, out, cv::Size(cols, rows), 0, 0, cv::INTER_LINEAR);
  return out;
}

cv::Vec3f SampleBilinear(const cv::Mat& tex, double u, double v) {
  u = std::clamp(u, 0.0, tex.cols - 1.001);
  v = std::clamp(v, 0.0, tex.rows - 1.001);
  const int u0 = static_cast<int>(u), v0 = static_cast<int>(v);
  const float a = static_cast<float>(u - u0), b = static_cast<float>(v - v0);
  const cv::Vec3f* r0 = tex.ptr<cv::Vec3f>(v0);
  const cv::Vec3f* r1 = tex.ptr<cv::Vec3f>(v0 + 1);
  return (1 - b) * ((1 - a) * r0[u0] + a * r0[u0 + 1]) + b * ((1 - a) * r1[u0] + a * r1[u0 + 1]);
}

}  // namespace nrslam::sim::detail
