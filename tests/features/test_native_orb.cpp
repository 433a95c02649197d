// Native ORB (CPU backend, the oracle of the CUDA one): determinism, the sampling pattern, caps
// and bucketing, rotation invariance, matches under a known homography, bad input.
#include <catch2/catch.hpp>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <set>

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

// Fraction of matches whose B point is within tol px of H * A point.
double CorrectFraction(const NativeOrbFeatures& fa, const NativeOrbFeatures& fb, const NativeOrbMatches& m,
                       const cv::Matx33d& H, double tol, int* correct = nullptr) {
  int good = 0;
  for (std::size_t i = 0; i < m.index_a.size(); ++i) {
    const auto& ka = fa.keypoints[m.index_a[i]];
    const auto& kb = fb.keypoints[m.index_b[i]];
    const cv::Vec3d p = H * cv::Vec3d(ka.x, ka.y, 1.0);
    good += std::hypot(p[0] / p[2] - kb.x, p[1] / p[2] - kb.y) < tol;
  }
  if (correct) *correct = good;
  return m.index_a.empty() ? 0.0 : static_cast<double>(good) / m.index_a.size();
}

}  // namespace

TEST_CASE("native orb: detection is deterministic and respects the cap", "[features][native_orb]") {
  const cv::Mat img = Texture(640, 480, 3);
  auto orb = NativeOrb::Create(test::CpuContext());
  REQUIRE(orb.ok());
  auto a = orb->Detect(img);
  auto b = orb->Detect(img);
  REQUIRE(a.ok());
  REQUIRE(b.ok());
  CHECK(a->backend == BackendKind::kCpu);
  REQUIRE(a->keypoints.size() == 1500);  // a random texture has far more corners than the cap
  REQUIRE(a->keypoints.size() == b->keypoints.size());
  bool same = true;
  for (std::size_t i = 0; i < a->keypoints.size(); ++i)
    same = same && a->keypoints[i].x == b->keypoints[i].x && a->keypoints[i].y == b->keypoints[i].y &&
           a->descriptors[i] == b->descriptors[i];
  CHECK(same);
  // Keypoints on every level, inside the image, with distinct descriptors.
  std::set<int> levels;
  for (const auto& k : a->keypoints) {
    levels.insert(k.level);
    CHECK(k.x >= 15);
    CHECK(k.y >= 15);
    CHECK(k.x <= 640 - 15);
    CHECK(k.y <= 480 - 15);
    CHECK(k.response > 0);
    CHECK(k.angle_deg >= 0);
    CHECK(k.angle_deg < 360);
  }
  CHECK(levels.size() == 4);
  std::set<NativeOrbDescriptor> distinct(a->descriptors.begin(), a->descriptors.end());
  CHECK(distinct.size() > 1450);
  // A copy of the same options on another context gives the same result (thread count does not matter).
  auto orb1 = NativeOrb::Create(Context::Cpu(1));
  auto c = orb1->Detect(img);
  REQUIRE(c.ok());
  REQUIRE(c->keypoints.size() == a->keypoints.size());
  CHECK(c->descriptors == a->descriptors);
}

TEST_CASE("native orb: the sampling pattern is fixed, inside the patch and balanced", "[features][native_orb]") {
  const auto p = NativeOrb::SamplingPattern();
  REQUIRE(p.size() == 256);
  CHECK(p == NativeOrb::SamplingPattern());
  double sx = 0, sy = 0;
  for (const auto& t : p) {
    CHECK(t[0] * t[0] + t[1] * t[1] <= 13 * 13);
    CHECK(t[2] * t[2] + t[3] * t[3] <= 13 * 13);
    CHECK((t[0] != t[2] || t[1] != t[3]));
    sx += t[0] + t[2];
    sy += t[1] + t[3];
  }
  CHECK(std::fabs(sx / 512) < 1.5);
  CHECK(std::fabs(sy / 512) < 1.5);
  // Bits of a random texture are set about half of the time.
  auto orb = NativeOrb::Create(test::CpuContext()).value();
  auto f = orb.Detect(Texture(640, 480, 4)).value();
  long ones = 0;
  for (const auto& d : f.descriptors)
    for (std::uint32_t w : d) ones += __builtin_popcount(w);
  const double frac = static_cast<double>(ones) / (256.0 * f.descriptors.size());
  CHECK(frac > 0.4);
  CHECK(frac < 0.6);
}

TEST_CASE("native orb: grid bucketing spreads keypoints", "[features][native_orb]") {
  // Texture only in the left quarter plus a faint texture elsewhere.
  cv::Mat img = Texture(640, 480, 5);
  cv::Mat faint = Texture(640, 480, 6);
  faint.convertTo(faint, CV_8U, 0.25, 96);
  faint(cv::Rect(0, 0, 160, 480)).copyTo(img(cv::Rect(160, 0, 160, 480)));
  img(cv::Rect(0, 0, 160, 480)).copyTo(img(cv::Rect(0, 0, 160, 480)));
  faint(cv::Rect(320, 0, 320, 480)).copyTo(img(cv::Rect(320, 0, 320, 480)));
  NativeOrbOptions o;
  o.fast_threshold = 8;
  auto plain = NativeOrb::Create(test::CpuContext(), o).value().Detect(img).value();
  o.grid_cols = 4;
  o.grid_rows = 3;
  auto grid = NativeOrb::Create(test::CpuContext(), o).value().Detect(img).value();
  auto right_share = [](const NativeOrbFeatures& f) {
    int n = 0;
    for (const auto& k : f.keypoints) n += k.x >= 320;
    return f.keypoints.empty() ? 0.0 : static_cast<double>(n) / f.keypoints.size();
  };
  INFO("plain " << plain.keypoints.size() << " right " << right_share(plain) << ", grid " << grid.keypoints.size()
                << " right " << right_share(grid));
  CHECK(grid.keypoints.size() <= 1500);
  CHECK(right_share(grid) > right_share(plain) + 0.1);
  CHECK(right_share(grid) > 0.35);
}

TEST_CASE("native orb: descriptors are rotation invariant", "[features][native_orb]") {
  const cv::Mat a = Texture(640, 480, 7);
  auto orb = NativeOrb::Create(test::CpuContext()).value();
  const auto fa = orb.Detect(a).value();
  for (double deg : {30.0, 90.0, 135.0}) {
    const cv::Point2f c(320, 240);
    const cv::Mat R = cv::getRotationMatrix2D(c, deg, 1.0);
    cv::Mat b;
    cv::warpAffine(a, b, R, a.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
    const auto fb = orb.Detect(b).value();
    const auto m = orb.Match(fa, fb).value();
    cv::Matx33d H(R.at<double>(0, 0), R.at<double>(0, 1), R.at<double>(0, 2), R.at<double>(1, 0), R.at<double>(1, 1),
                  R.at<double>(1, 2), 0, 0, 1);
    int good = 0;
    const double frac = CorrectFraction(fa, fb, m, H, 3.0, &good);
    INFO(deg << " deg: " << m.index_a.size() << " matches, " << good << " correct");
    CHECK(good >= 150);
    CHECK(frac >= 0.85);
    // Orientation follows the rotation (OpenCV's rotation matrix turns counter-clockwise on screen,
    // i.e. by -deg in image axes) for the correct matches.
    int agree = 0, n = 0;
    for (std::size_t i = 0; i < m.index_a.size(); ++i) {
      const auto& ka = fa.keypoints[m.index_a[i]];
      const auto& kb = fb.keypoints[m.index_b[i]];
      double d = std::fmod(kb.angle_deg - ka.angle_deg + deg + 720.0, 360.0);
      if (d > 180) d -= 360;
      ++n;
      agree += std::fabs(d) < 15;
    }
    CHECK(agree >= 0.8 * n);
  }
}

TEST_CASE("native orb: matches follow a known homography; FeatureMatcher runs it", "[features][native_orb]") {
  const cv::Mat a = Texture(640, 480, 9);
  const cv::Matx33d H(0.95, 0.08, 20, -0.06, 1.02, 10, 2e-5, -3e-5, 1);
  cv::Mat b;
  cv::warpPerspective(a, b, cv::Mat(H), a.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  FeatureMatcherOptions o;
  o.type = FeatureType::kNativeOrb;
  auto fm = FeatureMatcher::Create(test::CpuContext(), o);
  REQUIRE(fm.ok());
  auto m = fm->Match(a, b);
  REQUIRE(m.ok());
  CHECK(m->backend == BackendKind::kCpu);
  CHECK(m->num_features_a == 1500);
  REQUIRE(m->xa.size() >= 200);
  CHECK(static_cast<int>(m->xa.size()) <= o.max_matches);
  int good = 0;
  for (std::size_t i = 0; i < m->xa.size(); ++i) {
    const cv::Vec3d p = H * cv::Vec3d(m->xa[i].x(), m->xa[i].y(), 1.0);
    good += std::hypot(p[0] / p[2] - m->xb[i].x(), p[1] / p[2] - m->xb[i].y()) < 3.0;
    if (i > 0) CHECK(m->distance[i] >= m->distance[i - 1]);
  }
  INFO(good << " of " << m->xa.size() << " correct");
  CHECK(good >= 0.9 * m->xa.size());
  // Detect + Match(FeatureSet) gives the same; the set carries the native result and OpenCV-style descriptors.
  auto sa = fm->Detect(a).value();
  auto sb = fm->Detect(b).value();
  CHECK(sa.backend == BackendKind::kCpu);
  REQUIRE(sa.native != nullptr);
  CHECK(sa.descriptors.rows == 1500);
  CHECK(sa.descriptors.cols == 32);
  CHECK(sa.descriptors.type() == CV_8U);
  auto m2 = fm->Match(sa, sb).value();
  CHECK(m2.index_a == m->index_a);
  CHECK(m2.index_b == m->index_b);
  // The OpenCV-compatible descriptors give the same matches through the generic path.
  sa.native.reset();
  sb.native.reset();
  auto m3 = fm->Match(sa, sb).value();
  CHECK(m3.index_a.size() == m->index_a.size());
  CHECK(ToString(FeatureType::kNativeOrb) == "native-orb");
  CHECK(ParseFeatureType("Native-ORB").value() == FeatureType::kNativeOrb);
}

TEST_CASE("native orb: bad input gives typed errors; small or flat images give no features", "[features][native_orb]") {
  auto orb = NativeOrb::Create(test::CpuContext()).value();
  auto e = orb.Detect(cv::Mat());
  REQUIRE(!e.ok());
  CHECK(e.status().code() == StatusCode::kInvalidArgument);
  CHECK(e.status().message().find("empty") != std::string::npos);
  auto f = orb.Detect(cv::Mat(100, 100, CV_32F, cv::Scalar(0)));
  REQUIRE(!f.ok());
  CHECK(f.status().message().find("8-bit") != std::string::npos);
  auto g = orb.Detect(cv::Mat(100, 100, CV_8UC4, cv::Scalar(0)));
  CHECK(!g.ok());
  // Too small for any level, and a flat image: empty, not an error.
  auto tiny = orb.Detect(Texture(40, 40, 1));
  REQUIRE(tiny.ok());
  CHECK(tiny->keypoints.empty());
  auto flat = orb.Detect(cv::Mat(480, 640, CV_8U, cv::Scalar(128)));
  REQUIRE(flat.ok());
  CHECK(flat->keypoints.empty());
  auto none = orb.Match(*flat, *flat);
  REQUIRE(none.ok());
  CHECK(none->index_a.empty());
  // BGR input works and equals the gray conversion.
  cv::Mat gray = Texture(320, 240, 2), bgr;
  cv::cvtColor(gray, bgr, cv::COLOR_GRAY2BGR);
  CHECK(orb.Detect(bgr)->descriptors == orb.Detect(gray)->descriptors);
  // Options name the field.
  auto bad = [](auto mutate, const char* field) {
    NativeOrbOptions o;
    mutate(o);
    auto r = NativeOrb::Create(test::CpuContext(), o);
    REQUIRE(!r.ok());
    CHECK(r.status().code() == StatusCode::kInvalidArgument);
    CHECK(r.status().message().find(field) != std::string::npos);
  };
  bad([](NativeOrbOptions& o) { o.max_features = 0; }, "max_features");
  bad([](NativeOrbOptions& o) { o.fast_threshold = 0; }, "fast_threshold");
  bad([](NativeOrbOptions& o) { o.num_levels = 9; }, "num_levels");
  bad([](NativeOrbOptions& o) { o.scale_factor = 1.0; }, "scale_factor");
  bad([](NativeOrbOptions& o) { o.scale_factor = std::nan(""); }, "scale_factor");
  bad([](NativeOrbOptions& o) { o.grid_cols = 3; }, "grid_cols");
  CHECK(!NativeOrb::Create(Context()).ok());
  FeatureMatcherOptions fo;
  fo.type = FeatureType::kNativeOrb;
  fo.native.num_levels = 0;
  auto fm = FeatureMatcher::Create(fo);
  REQUIRE(!fm.ok());
  CHECK(fm.status().message().find("num_levels") != std::string::npos);
  // Match options and inconsistent sets.
  auto fa = orb.Detect(Texture(320, 240, 3)).value();
  NativeOrbMatchOptions mo;
  mo.ratio = 0;
  CHECK(!orb.Match(fa, fa, mo).ok());
  mo = {};
  mo.max_matches = 0;
  CHECK(!orb.Match(fa, fa, mo).ok());
  auto broken = fa;
  broken.descriptors.pop_back();
  auto r = orb.Match(broken, fa);
  REQUIRE(!r.ok());
  CHECK(r.status().message().find("counts differ") != std::string::npos);
}
