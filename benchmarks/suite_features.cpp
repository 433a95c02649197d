// nrslam_bench --suite features: ORB detection + description + matching (ratio test, mutual check)
// of a 640 x 480 textured pair, 1500 features: OpenCV's ORB/AKAZE/SIFT (CPU), and the native ORB
// (nrslam/features/native_orb.hpp) on every requested backend, detection + description of one
// frame and matching of two feature sets timed separately (CUDA records are skipped by the
// harness when no GPU is visible).
#include <opencv2/imgproc.hpp>

#include "bench.hpp"
#include "nrslam/features/feature_matcher.hpp"
#include "nrslam/features/native_orb.hpp"

namespace {

using namespace nrslam;
using namespace nrslam::bench;

void Run(const SuiteEnv& env, Reporter& reporter) {
  cv::Mat a(480, 640, CV_8U);
  cv::RNG rng(1);
  rng.fill(a, cv::RNG::UNIFORM, 0, 255);
  cv::GaussianBlur(a, a, cv::Size(0, 0), 2.0);
  cv::normalize(a, a, 0, 255, cv::NORM_MINMAX);
  cv::Mat b;
  const cv::Mat M = (cv::Mat_<double>(2, 3) << 0.99, -0.05, 15, 0.05, 0.99, -8);
  cv::warpAffine(a, b, M, a.size());
  for (FeatureType t : {FeatureType::kOrb, FeatureType::kAkaze, FeatureType::kSift}) {
    FeatureMatcherOptions o;
    o.type = t;
    auto fm = Check(FeatureMatcher::Create(o), "FeatureMatcher::Create");
    FeatureMatches last;
    const Context ctx = env.contexts.front().is_cuda() ? Context::Cpu() : env.contexts.front();
    Record r;
    r.suite = "features";
    r.case_name = std::string(ToString(t)) + "_640x480_1500";
    r.backend = "cpu";
    r.device = "cpu (OpenCV threads)";
    r.items = 2;  // frames per repetition
    r.samples_ms = TimeRepeated(ctx, 1, env.quick ? 2 : 5, [&] { last = Check(fm.Match(a, b), "Match"); });
    r.Metric("features_a", double(last.num_features_a));
    r.Metric("matches", double(last.xa.size()));
    reporter.Add(std::move(r));
  }
  for (const Context& ctx : env.contexts) {
    auto orb = Check(NativeOrb::Create(ctx), "NativeOrb::Create");
    NativeOrbFeatures fa, fb;
    Record d;
    d.suite = "features";
    d.case_name = "native_orb_detect_640x480_1500";
    d.backend = std::string(ToString(ctx.backend()));
    d.device = ctx.device_name();
    d.items = 1;  // frames
    d.samples_ms = TimeRepeated(ctx, 2, env.quick ? 5 : 30, [&] { fa = Check(orb.Detect(a), "NativeOrb::Detect"); });
    fb = Check(orb.Detect(b), "NativeOrb::Detect");
    d.Metric("features_a", double(fa.keypoints.size()));
    d.Metric("features_b", double(fb.keypoints.size()));
    reporter.Add(std::move(d));
    NativeOrbMatches m;
    Record r;
    r.suite = "features";
    r.case_name = "native_orb_match_1500x1500";
    r.backend = std::string(ToString(ctx.backend()));
    r.device = ctx.device_name();
    r.items = 1;  // frame pairs
    r.samples_ms = TimeRepeated(ctx, 2, env.quick ? 5 : 30, [&] { m = Check(orb.Match(fa, fb), "NativeOrb::Match"); });
    r.Metric("matches", double(m.index_a.size()));
    r.Metric("match_backend", std::string(ToString(m.backend)));
    reporter.Add(std::move(r));
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("features", "OpenCV ORB/AKAZE/SIFT and native ORB (CPU, CUDA) on a 640x480 pair, 1500 features", Run);
