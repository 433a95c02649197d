// nrslam_bench --suite stereo: StereoMatcher (CPU and CUDA) and OpenCV StereoSGBM (SGBM_3WAY,
// the nrslam_stereo_eval baseline parameters) on the same synthetic input: a random-texture
// slanted plane (disparity 20..~100 px) at 640x480 and 1280x1024, 128 disparities, 4 and 8 paths.
#include <cmath>
#include <random>

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "bench.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"

namespace nrslam::bench {
namespace {

struct Pair {
  cv::Mat left, right, truth;
};

// Left: blurred uniform noise; right(xr) = left(x) with xr = x - d(x), d = a + bx x + by y.
Pair MakePair(int w, int h) {
  Pair p;
  cv::Mat noise(h, w, CV_32FC1);
  std::mt19937 rng(1234);
  std::uniform_real_distribution<float> u(0.f, 255.f);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) noise.at<float>(y, x) = u(rng);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 1.0);
  cv::normalize(noise, noise, 10, 240, cv::NORM_MINMAX);
  noise.convertTo(p.left, CV_8UC1);
  p.right.create(h, w, CV_8UC1);
  p.truth.create(h, w, CV_32FC1);
  const double a = 20.0, bx = 60.0 / w, by = 20.0 / h;
  for (int y = 0; y < h; ++y) {
    const double ay = a + by * y;
    for (int x = 0; x < w; ++x) p.truth.at<float>(y, x) = static_cast<float>(ay + bx * x);
    for (int xr = 0; xr < w; ++xr) {
      const double xl = std::clamp((xr + ay) / (1.0 - bx), 0.0, w - 1.0);
      const int x0 = static_cast<int>(xl), x1 = std::min(x0 + 1, w - 1);
      const double t = xl - x0;
      p.right.at<std::uint8_t>(y, xr) =
          cv::saturate_cast<std::uint8_t>((1 - t) * p.left.at<std::uint8_t>(y, x0) + t * p.left.at<std::uint8_t>(y, x1));
    }
  }
  return p;
}

// bad-1 (%) over x >= 128 (invalid counts as bad) and density (%) there.
void Accuracy(const cv::Mat& disp, const cv::Mat& valid, const cv::Mat& truth, double* bad1, double* density) {
  long n = 0, bad = 0, nv = 0;
  for (int y = 0; y < truth.rows; ++y)
    for (int x = 128; x < truth.cols; ++x) {
      ++n;
      if (!valid.at<std::uint8_t>(y, x)) {
        ++bad;
        continue;
      }
      ++nv;
      bad += std::fabs(disp.at<float>(y, x) - truth.at<float>(y, x)) > 1.0f;
    }
  *bad1 = 100.0 * bad / std::max(1L, n);
  *density = 100.0 * nv / std::max(1L, n);
}

void Run(const SuiteEnv& env, Reporter& reporter) {
  std::vector<std::pair<int, int>> sizes = {{640, 480}, {1280, 1024}};
  if (env.quick) sizes.resize(1);
  const int repeats = env.quick ? 2 : 5;
  constexpr int kDisp = 128;
  for (const auto& [w, h] : sizes) {
    const Pair pair = MakePair(w, h);
    const std::string size = std::to_string(w) + "x" + std::to_string(h) + "x" + std::to_string(kDisp);
    for (const Context& ctx : env.contexts) {
      // On CUDA also without the speckle filter (which runs on the device there), to show its cost.
      std::vector<std::pair<int, bool>> configs = {{4, true}, {8, true}};
      if (ctx.is_cuda()) configs.insert(configs.end(), {{4, false}, {8, false}});
      for (const auto& [paths, speckle] : configs) {
        StereoOptions o;
        o.max_disparity = kDisp;
        o.num_paths = paths;
        if (!speckle) o.speckle_window = 0;
        auto m = Check(StereoMatcher::Create(ctx, o), "StereoMatcher::Create");
        StereoResult res;
        Record r;
        r.suite = "stereo";
        r.case_name = "nrslam_sgm_" + size + "_" + std::to_string(paths) + "paths" + (speckle ? "" : "_nospeckle");
        r.samples_ms = TimeRepeated(ctx, 1, repeats, [&] { res = Check(m.Compute(pair.left, pair.right), "Compute"); });
        r.backend = std::string(ToString(res.backend));
        r.device = ctx.device_name();
        r.items = static_cast<double>(w) * h;
        double bad1 = 0, density = 0;
        Accuracy(res.disparity, res.valid, pair.truth, &bad1, &density);
        r.Metric("input", std::string("synthetic random-texture slanted plane, d 20..100 px"));
        r.Metric("width", static_cast<double>(w));
        r.Metric("height", static_cast<double>(h));
        r.Metric("disparities", static_cast<double>(kDisp));
        r.Metric("paths", static_cast<double>(paths));
        r.Metric("speckle_filter", speckle);
        r.Metric("bad1_pct", bad1);
        r.Metric("density_pct", density);
        r.Metric("includes", std::string(ctx.is_cuda() ? "grey conversion, upload, all stages (speckle filter on the device), "
                                                          "download into page-locked result images"
                                                        : "grey conversion, all stages, speckle filter"));
        reporter.Add(std::move(r));
      }
      if (ctx.is_cuda()) continue;
      // OpenCV baseline on the CPU context's thread count.
      const int old_threads = cv::getNumThreads();
      cv::setNumThreads(ctx.num_threads());
      const int cn = pair.left.channels();
      auto sgbm = cv::StereoSGBM::create(0, kDisp, 5, 8 * cn * 25, 32 * cn * 25, 1, 0, 10, 100, 2,
                                         cv::StereoSGBM::MODE_SGBM_3WAY);
      cv::Mat raw;
      Record r;
      r.suite = "stereo";
      r.case_name = "opencv_sgbm_3way_" + size;
      r.samples_ms = TimeRepeated(ctx, 1, repeats, [&] { sgbm->compute(pair.left, pair.right, raw); });
      cv::setNumThreads(old_threads);
      r.backend = "cpu";
      r.device = ctx.device_name();
      r.items = static_cast<double>(w) * h;
      cv::Mat disp(raw.size(), CV_32FC1), valid(raw.size(), CV_8UC1);
      for (int y = 0; y < raw.rows; ++y)
        for (int x = 0; x < raw.cols; ++x) {
          const short v = raw.at<short>(y, x);
          valid.at<std::uint8_t>(y, x) = v >= 0 ? 255 : 0;
          disp.at<float>(y, x) = v / 16.0f;
        }
      double bad1 = 0, density = 0;
      Accuracy(disp, valid, pair.truth, &bad1, &density);
      r.Metric("input", std::string("synthetic random-texture slanted plane, d 20..100 px"));
      r.Metric("width", static_cast<double>(w));
      r.Metric("height", static_cast<double>(h));
      r.Metric("disparities", static_cast<double>(kDisp));
      r.Metric("params", std::string("SGBM_3WAY blockSize 5 P1 200 P2 800 uniquenessRatio 10 speckle 100/2 "
                                     "disp12MaxDiff 1"));
      r.Metric("bad1_pct", bad1);
      r.Metric("density_pct", density);
      reporter.Add(std::move(r));
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("stereo", "dense stereo: nrslam SGM (CPU, CUDA) vs OpenCV StereoSGBM, 640x480 and 1280x1024 x128",
                   Run);

}  // namespace nrslam::bench
