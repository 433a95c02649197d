// nrslam_bench --suite stereo_interleaved: the CPU speed target of the stereo issue ("default
// configuration <= 0.5 x SGBM's time at 640 x 480 x 128, same run") measured so that a shared,
// loaded machine biases both methods alike: nrslam (default options, CPU context) and OpenCV
// StereoSGBM (SGBM_3WAY, the nrslam_stereo_eval baseline parameters, same thread count) are
// called alternately, one call each per round, on the stereo suite's synthetic input. Records:
// both methods' wall times, and the ratio of their medians and of their process CPU times.
#include <algorithm>
#include <chrono>
#include <ctime>
#include <random>

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "bench.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"

namespace nrslam::bench {
namespace {

double ProcessCpuMs() {
  timespec ts;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0.0 : v[v.size() / 2];
}

// The stereo suite's input: blurred uniform noise, right(xr) = left(x), d = 20 + 60 x / w + 20 y / h.
void MakePair(int w, int h, cv::Mat* left, cv::Mat* right) {
  cv::Mat noise(h, w, CV_32FC1);
  std::mt19937 rng(1234);
  std::uniform_real_distribution<float> u(0.f, 255.f);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) noise.at<float>(y, x) = u(rng);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 1.0);
  cv::normalize(noise, noise, 10, 240, cv::NORM_MINMAX);
  noise.convertTo(*left, CV_8UC1);
  right->create(h, w, CV_8UC1);
  const double a = 20.0, bx = 60.0 / w, by = 20.0 / h;
  for (int y = 0; y < h; ++y) {
    const double ay = a + by * y;
    for (int xr = 0; xr < w; ++xr) {
      const double xl = std::clamp((xr + ay) / (1.0 - bx), 0.0, w - 1.0);
      const int x0 = static_cast<int>(xl), x1 = std::min(x0 + 1, w - 1);
      const double t = xl - x0;
      right->at<std::uint8_t>(y, xr) = cv::saturate_cast<std::uint8_t>((1 - t) * left->at<std::uint8_t>(y, x0) +
                                                                       t * left->at<std::uint8_t>(y, x1));
    }
  }
}

void Run(const SuiteEnv& env, Reporter& reporter) {
  constexpr int kW = 640, kH = 480, kDisp = 128;
  const int rounds = env.quick ? 5 : 21;
  cv::Mat left, right;
  MakePair(kW, kH, &left, &right);
  for (const Context& ctx : env.contexts) {
    if (ctx.is_cuda()) continue;
    StereoOptions o;  // the default configuration
    o.max_disparity = kDisp;
    auto m = Check(StereoMatcher::Create(ctx, o), "StereoMatcher::Create");
    const int old_threads = cv::getNumThreads();
    cv::setNumThreads(ctx.num_threads());
    auto sgbm = cv::StereoSGBM::create(0, kDisp, 5, 8 * 25, 32 * 25, 1, 0, 10, 100, 2, cv::StereoSGBM::MODE_SGBM_3WAY);
    cv::Mat raw;
    StereoResult res;
    for (int i = 0; i < 2; ++i) {  // warm-up: buffers of both
      res = Check(m.Compute(left, right), "Compute");
      sgbm->compute(left, right, raw);
    }
    std::vector<double> t_nr, t_cv, c_nr, c_cv;
    using clock = std::chrono::steady_clock;
    for (int i = 0; i < rounds; ++i) {
      auto t0 = clock::now();
      double c0 = ProcessCpuMs();
      res = Check(m.Compute(left, right), "Compute");
      c_nr.push_back(ProcessCpuMs() - c0);
      t_nr.push_back(std::chrono::duration<double, std::milli>(clock::now() - t0).count());
      t0 = clock::now();
      c0 = ProcessCpuMs();
      sgbm->compute(left, right, raw);
      c_cv.push_back(ProcessCpuMs() - c0);
      t_cv.push_back(std::chrono::duration<double, std::milli>(clock::now() - t0).count());
    }
    cv::setNumThreads(old_threads);
    const double ratio_wall = Median(t_nr) / Median(t_cv);
    const double ratio_cpu = Median(c_nr) / Median(c_cv);
    const std::string size = std::to_string(kW) + "x" + std::to_string(kH) + "x" + std::to_string(kDisp);
    for (int method = 0; method < 2; ++method) {
      Record r;
      r.suite = "stereo_interleaved";
      r.case_name = (method == 0 ? "nrslam_sgm_default_" : "opencv_sgbm_3way_") + size;
      r.samples_ms = method == 0 ? t_nr : t_cv;
      r.backend = "cpu";
      r.device = ctx.device_name();
      r.items = static_cast<double>(kW) * kH;
      r.Metric("input", std::string("synthetic random-texture slanted plane, d 20..100 px"));
      r.Metric("rounds", static_cast<double>(rounds));
      r.Metric("cpu_time_median_ms", Median(method == 0 ? c_nr : c_cv));
      if (method == 0) {
        r.Metric("paths", static_cast<double>(o.num_paths));
        r.Metric("ratio_to_sgbm_wall_median", ratio_wall);
        r.Metric("ratio_to_sgbm_cpu_time_median", ratio_cpu);
        r.Metric("target_ratio", 0.5);
      } else {
        r.Metric("params", std::string("SGBM_3WAY blockSize 5 P1 200 P2 800 uniquenessRatio 10 speckle 100/2 "
                                       "disp12MaxDiff 1"));
      }
      reporter.Add(std::move(r));
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("stereo_interleaved",
                   "stereo CPU speed target: nrslam default vs OpenCV SGBM_3WAY called alternately, 640x480x128",
                   Run);

}  // namespace nrslam::bench
