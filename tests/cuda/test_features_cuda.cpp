// Native ORB on CUDA against the CPU oracle. Both backends run the same integer element functions,
// so the stated tolerances are tight: >= 99 % of the CPU keypoints have a CUDA keypoint at the same
// level-0 position (within 0.01 px) and level; of those pairs >= 99 % have identical descriptors
// and >= 99.5 % of all descriptor bits agree; the match sets (index pairs) agree on >= 98 % of the
// CPU matches; the CUDA matcher on CUDA-detected features equals the CPU matcher on the same
// descriptors exactly. Synthetic textures (plain, rotated, warped) and the shared graf pair.
#include <catch2/catch.hpp>
#include <cmath>
#include <map>
#include <set>
#include <tuple>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "nrslam/features/feature_matcher.hpp"
#include "nrslam/features/native_orb.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

cv::Mat Texture(int w, int h, unsigned seed) {
  cv::Mat m(h, w, CV_8U);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0, 255);
  cv::GaussianBlur(m, m, cv::Size(0, 0), 2.0);
  cv::normalize(m, m, 0, 255, cv::NORM_MINMAX);
  return m;
}

void CompareDetect(const NativeOrbFeatures& c, const NativeOrbFeatures& g, const std::string& what) {
  CHECK(c.backend == BackendKind::kCpu);
  CHECK(g.backend == BackendKind::kCuda);
  REQUIRE(c.keypoints.size() == c.descriptors.size());
  REQUIRE(g.keypoints.size() == g.descriptors.size());
  std::map<std::pair<long, long>, std::size_t> at;
  for (std::size_t i = 0; i < g.keypoints.size(); ++i)
    at[{std::lround(g.keypoints[i].x * 100), std::lround(g.keypoints[i].y * 100) * 16 + g.keypoints[i].level}] = i;
  std::size_t paired = 0, same_desc = 0;
  long bits_same = 0;
  for (std::size_t i = 0; i < c.keypoints.size(); ++i) {
    const auto& k = c.keypoints[i];
    auto it = at.find({std::lround(k.x * 100), std::lround(k.y * 100) * 16 + k.level});
    if (it == at.end()) continue;
    ++paired;
    const auto& dg = g.descriptors[it->second];
    same_desc += dg == c.descriptors[i];
    for (int w = 0; w < 8; ++w) bits_same += 32 - __builtin_popcount(dg[w] ^ c.descriptors[i][w]);
  }
  INFO(what << ": cpu " << c.keypoints.size() << " cuda " << g.keypoints.size() << " paired " << paired
            << " same descriptors " << same_desc << " bits same " << bits_same);
  REQUIRE(!c.keypoints.empty());
  CHECK(std::abs(static_cast<long>(c.keypoints.size()) - static_cast<long>(g.keypoints.size())) <=
        static_cast<long>(c.keypoints.size() / 100));
  CHECK(paired >= 0.99 * c.keypoints.size());
  CHECK(same_desc >= 0.99 * paired);
  CHECK(bits_same >= 0.995 * 256.0 * paired);
}

void ComparePair(const cv::Mat& a, const cv::Mat& b, const NativeOrbOptions& o, const std::string& what) {
  auto cpu = NativeOrb::Create(test::CpuContext(), o);
  auto gpu = NativeOrb::Create(test::CudaContext(), o);
  REQUIRE(cpu.ok());
  REQUIRE(gpu.ok());
  auto ca = cpu->Detect(a), cb = cpu->Detect(b);
  auto ga = gpu->Detect(a), gb = gpu->Detect(b);
  INFO(what << ": " << ga.status().ToString() << " / " << gb.status().ToString());
  REQUIRE(ca.ok());
  REQUIRE(cb.ok());
  REQUIRE(ga.ok());
  REQUIRE(gb.ok());
  CompareDetect(*ca, *ga, what + " A");
  CompareDetect(*cb, *gb, what + " B");
  auto cm = cpu->Match(*ca, *cb);
  auto gm = gpu->Match(*ga, *gb);
  REQUIRE(cm.ok());
  REQUIRE(gm.ok());
  CHECK(cm->backend == BackendKind::kCpu);
  CHECK(gm->backend == BackendKind::kCuda);
  // Match sets compared by keypoint positions (indices may differ where keypoint sets differ).
  auto key = [](const NativeOrbFeatures& fa, const NativeOrbFeatures& fb, int ia, int ib) {
    const auto& p = fa.keypoints[ia];
    const auto& q = fb.keypoints[ib];
    return std::make_tuple(std::lround(p.x * 100), std::lround(p.y * 100), std::lround(q.x * 100), std::lround(q.y * 100));
  };
  std::set<std::tuple<long, long, long, long>> gset;
  for (std::size_t i = 0; i < gm->index_a.size(); ++i) gset.insert(key(*ga, *gb, gm->index_a[i], gm->index_b[i]));
  std::size_t common = 0;
  for (std::size_t i = 0; i < cm->index_a.size(); ++i) common += gset.count(key(*ca, *cb, cm->index_a[i], cm->index_b[i]));
  INFO(what << ": cpu matches " << cm->index_a.size() << " cuda " << gm->index_a.size() << " common " << common);
  REQUIRE(cm->index_a.size() > 0);
  CHECK(common >= 0.98 * cm->index_a.size());
  CHECK(std::abs(static_cast<long>(cm->index_a.size()) - static_cast<long>(gm->index_a.size())) <=
        static_cast<long>(cm->index_a.size() / 50 + 1));
  // The device matcher equals the CPU matcher on the very same (CUDA-detected) descriptors.
  NativeOrbFeatures ha = *ga, hb = *gb;
  ha.device.reset();
  hb.device.reset();
  auto hm = gpu->Match(ha, hb);  // no device data: runs on the CPU
  REQUIRE(hm.ok());
  CHECK(hm->backend == BackendKind::kCpu);
  CHECK(hm->index_a == gm->index_a);
  CHECK(hm->index_b == gm->index_b);
  CHECK(hm->distance == gm->distance);
  CHECK(hm->rejected_ratio == gm->rejected_ratio);
  CHECK(hm->rejected_mutual == gm->rejected_mutual);
}

}  // namespace

TEST_CASE("CUDA native ORB matches the CPU on synthetic pairs", "[cuda][features]") {
  const cv::Mat a = Texture(640, 480, 11);
  cv::Mat rot, warp;
  cv::warpAffine(a, rot, cv::getRotationMatrix2D(cv::Point2f(320, 240), 35, 1.0), a.size(), cv::INTER_LINEAR,
                 cv::BORDER_REFLECT);
  const cv::Matx33d H(0.95, 0.08, 20, -0.06, 1.02, 10, 2e-5, -3e-5, 1);
  cv::warpPerspective(a, warp, cv::Mat(H), a.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  NativeOrbOptions o;
  ComparePair(a, rot, o, "rotated 35 deg");
  ComparePair(a, warp, o, "homography");
  o.grid_cols = 8;
  o.grid_rows = 6;
  o.num_levels = 6;
  o.scale_factor = 1.2;
  ComparePair(a, warp, o, "grid 8x6, 6 levels");
  // Odd sizes exercise partial tiles and level rounding.
  ComparePair(Texture(333, 251, 12), Texture(333, 251, 12), NativeOrbOptions{}, "333x251");
}

TEST_CASE("CUDA native ORB matches the CPU on the graf pair", "[cuda][features]") {
  auto dir = test::DataPath("oxford_affine_graf", "CUDA native ORB on graf");
  if (!dir) return;
  const cv::Mat a = cv::imread(*dir + "/img1.png", cv::IMREAD_GRAYSCALE);
  const cv::Mat b = cv::imread(*dir + "/img2.png", cv::IMREAD_GRAYSCALE);
  REQUIRE(!a.empty());
  REQUIRE(!b.empty());
  ComparePair(a, b, NativeOrbOptions{}, "graf 1-2");
}

TEST_CASE("CUDA FeatureMatcher runs native ORB on the device and reports it", "[cuda][features]") {
  FeatureMatcherOptions o;
  o.type = FeatureType::kNativeOrb;
  auto fm = FeatureMatcher::Create(test::CudaContext(), o);
  REQUIRE(fm.ok());
  const cv::Mat a = Texture(640, 480, 13);
  cv::Mat b;
  const cv::Mat shift = (cv::Mat_<double>(2, 3) << 1, 0, 12, 0, 1, -7);
  cv::warpAffine(a, b, shift, a.size());
  auto sa = fm->Detect(a);
  REQUIRE(sa.ok());
  CHECK(sa->backend == BackendKind::kCuda);
  auto m = fm->Match(a, b);
  REQUIRE(m.ok());
  CHECK(m->backend == BackendKind::kCuda);
  REQUIRE(m->xa.size() >= 200);
  int good = 0;
  for (std::size_t i = 0; i < m->xa.size(); ++i) good += (m->xb[i] - m->xa[i] - Eigen::Vector2d(12, -7)).norm() < 2.0;
  CHECK(good >= 0.95 * m->xa.size());
  // Empty and flat images.
  CHECK(!fm->Detect(cv::Mat()).ok());
  auto flat = fm->Detect(cv::Mat(480, 640, CV_8U, cv::Scalar(50)));
  REQUIRE(flat.ok());
  CHECK(flat->keypoints.empty());
}
