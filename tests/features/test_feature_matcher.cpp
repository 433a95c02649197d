#include <catch2/catch.hpp>
#include <fstream>
#include <opencv2/features2d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "nrslam/features/feature_matcher.hpp"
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
}  // namespace

TEST_CASE("features: ORB matches of a shifted texture follow the shift", "[features]") {
  const cv::Mat a = Texture(640, 480, 1);
  const cv::Mat M = (cv::Mat_<double>(2, 3) << 1, 0, 12, 0, 1, -7);
  cv::Mat b;
  cv::warpAffine(a, b, M, a.size());
  for (FeatureType t : {FeatureType::kOrb, FeatureType::kAkaze, FeatureType::kSift}) {
    FeatureMatcherOptions o;
    o.type = t;
    auto fm = FeatureMatcher::Create(o);
    REQUIRE(fm.ok());
    auto m = fm->Match(a, b);
    REQUIRE(m.ok());
    INFO(ToString(t) << ": " << m->xa.size() << " matches of " << m->num_features_a << " features");
    REQUIRE(m->xa.size() >= 50);
    CHECK(static_cast<int>(m->xa.size()) <= o.max_matches);
    CHECK(m->num_features_a <= o.max_features);
    int good = 0;
    for (std::size_t i = 0; i < m->xa.size(); ++i)
      if ((m->xb[i] - m->xa[i] - Eigen::Vector2d(12, -7)).norm() < 2.0) ++good;
    CHECK(good >= 0.9 * m->xa.size());
  }
}

TEST_CASE("features: caps, options and bad images", "[features]") {
  FeatureMatcherOptions o;
  o.max_matches = 20;
  auto fm = FeatureMatcher::Create(o).value();
  const cv::Mat a = Texture(320, 240, 2);
  auto m = fm.Match(a, a);
  REQUIRE(m.ok());
  CHECK(m->xa.size() == 20u);
  CHECK(m->capped > 0);
  auto bad = fm.Match(cv::Mat(), a);
  REQUIRE(!bad.ok());
  CHECK_THAT(bad.status().message(), Catch::Contains("image A is empty"));
  bad = fm.Match(a, cv::Mat(10, 10, CV_32F));
  REQUIRE(!bad.ok());
  CHECK_THAT(bad.status().message(), Catch::Contains("image B"));
  // A flat image has no features: empty result, not an error.
  auto flat = fm.Match(cv::Mat(100, 100, CV_8U, cv::Scalar(7)), a);
  REQUIRE(flat.ok());
  CHECK(flat->xa.empty());
  o.ratio = 0;
  CHECK(!FeatureMatcher::Create(o).ok());
  CHECK(ParseFeatureType("AKAZE").value() == FeatureType::kAkaze);
  CHECK(!ParseFeatureType("surf").ok());
}

TEST_CASE("features: lifting to 3D drops and counts matches without depth", "[features]") {
  FeatureMatches m;
  m.xa = {{10, 10}, {20, 20}, {30, 30}, {-5, 3}};
  m.xb = {{11, 10}, {21, 20}, {31, 30}, {1, 1}};
  CameraIntrinsics c;
  c.width = 64;
  c.height = 48;
  c.fx = c.fy = 50;
  c.cx = 32;
  c.cy = 24;
  cv::Mat da(48, 64, CV_32F, cv::Scalar(2.0f)), db(48, 64, CV_16U, cv::Scalar(1500));
  da.at<float>(20, 20) = 0;                                        // invalid in A
  db.at<std::uint16_t>(30, 31) = 0;                                // invalid in B
  auto l = LiftMatchesTo3D(m, da, db, c, c, 0.001);
  REQUIRE(l.ok());
  CHECK(l->dropped_no_depth == 3);  // two zero depths + one outside the image
  REQUIRE(l->pa.size() == 1u);
  CHECK(l->pa[0].z() == Approx(2.0));
  CHECK(l->pb[0].z() == Approx(1.5));
  CHECK(l->pa[0].x() == Approx((10 - 32) / 50.0 * 2.0));
  cv::Mat wrong(10, 10, CV_32F, cv::Scalar(1));
  CHECK(!LiftMatchesTo3D(m, wrong, db, c, c).ok());
  da.at<float>(10, 10) = std::numeric_limits<float>::quiet_NaN();
  CHECK(LiftMatchesTo3D(m, da, db, c, c).value().dropped_no_depth == 4);
}

TEST_CASE("features: ORB on the graf pair gives many matches", "[features][data]") {
  auto dir = test::DataPath("oxford_affine_graf", "graf ORB matching");
  if (!dir) return;
  const cv::Mat a = cv::imread(*dir + "/img1.png", cv::IMREAD_GRAYSCALE);
  const cv::Mat b = cv::imread(*dir + "/img2.png", cv::IMREAD_GRAYSCALE);
  REQUIRE(!a.empty());
  auto m = FeatureMatcher::Create().value().Match(a, b);
  REQUIRE(m.ok());
  CHECK(m->xa.size() >= 100u);
}

namespace {
// The reference rule with OpenCV's brute-force matcher (the library's ORB path before the native
// host matcher): two nearest for the ratio test, the reverse nearest for the mutual check, the
// max_matches smallest distances kept (stable: ties in A order).
std::vector<std::pair<int, int>> BruteForceReference(const FeatureSet& a, const FeatureSet& b,
                                                     const FeatureMatcherOptions& o, int* rejected_ratio,
                                                     int* rejected_mutual, int* capped) {
  cv::BFMatcher bf(cv::NORM_HAMMING, false);
  std::vector<std::vector<cv::DMatch>> ab, ba;
  bf.knnMatch(a.descriptors, b.descriptors, ab, 2);
  bf.knnMatch(b.descriptors, a.descriptors, ba, 1);
  std::vector<cv::DMatch> kept;
  *rejected_ratio = *rejected_mutual = *capped = 0;
  for (const auto& m : ab) {
    if (o.ratio < 1 && m.size() >= 2 && !(m[0].distance < o.ratio * m[1].distance)) {
      ++*rejected_ratio;
      continue;
    }
    if (o.mutual_check && (ba[m[0].trainIdx].empty() || ba[m[0].trainIdx][0].trainIdx != m[0].queryIdx)) {
      ++*rejected_mutual;
      continue;
    }
    kept.push_back(m[0]);
  }
  std::stable_sort(kept.begin(), kept.end(), [](const cv::DMatch& x, const cv::DMatch& y) { return x.distance < y.distance; });
  if (static_cast<int>(kept.size()) > o.max_matches) {
    *capped = static_cast<int>(kept.size()) - o.max_matches;
    kept.resize(o.max_matches);
  }
  std::vector<std::pair<int, int>> out;
  for (const auto& m : kept) out.push_back({m.queryIdx, m.trainIdx});
  return out;
}
}  // namespace

TEST_CASE("features: host ORB matching equals OpenCV's brute-force rule, pair for pair", "[features]") {
  // Textures with a shift and with a stronger warp (more ambiguity: ratio and mutual rejections, ties).
  const cv::Mat a = Texture(640, 480, 3);
  cv::Mat b1, b2;
  const cv::Mat M1 = (cv::Mat_<double>(2, 3) << 1, 0, 9, 0, 1, 4);
  const cv::Mat M2 = (cv::Mat_<double>(2, 3) << 0.93, 0.2, 20, -0.18, 0.95, 30);
  cv::warpAffine(a, b1, M1, a.size());
  cv::warpAffine(a, b2, M2, a.size());
  struct Rule {
    int max_matches;
    double ratio;
    bool mutual;
  };
  for (const cv::Mat* b : {&b1, &b2}) {
    for (const Rule rule : {Rule{500, 0.8, true}, Rule{120, 0.8, true}, Rule{500, 1.0, true}, Rule{500, 0.8, false},
                            Rule{1500, 1.0, false}}) {
      FeatureMatcherOptions o;
      o.max_matches = rule.max_matches;
      o.ratio = rule.ratio;
      o.mutual_check = rule.mutual;
      auto fm = FeatureMatcher::Create(o).value();
      const FeatureSet fa = fm.Detect(a).value(), fb = fm.Detect(*b).value();
      const FeatureMatches m = fm.Match(fa, fb).value();
      int rr = 0, rm = 0, cap = 0;
      const auto ref = BruteForceReference(fa, fb, o, &rr, &rm, &cap);
      INFO("max_matches " << rule.max_matches << ", ratio " << rule.ratio << ", mutual " << rule.mutual << ": "
                          << m.xa.size() << " matches, reference " << ref.size());
      CHECK(m.capped == cap);
      REQUIRE(ref.size() >= 50);
      REQUIRE(m.index_a.size() == ref.size());
      int same = 0;
      for (std::size_t i = 0; i < ref.size(); ++i) same += m.index_a[i] == ref[i].first && m.index_b[i] == ref[i].second;
      CHECK(same == static_cast<int>(ref.size()));
      CHECK(m.rejected_ratio == rr);
      CHECK(m.rejected_mutual == rm);
      for (std::size_t i = 1; i < m.distance.size(); ++i) CHECK(m.distance[i - 1] <= m.distance[i]);
    }
  }
}
