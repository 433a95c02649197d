// Sparse anchors against a ring of keyframes: shifted texture with known 3D shift, ring size, caps.
#include <catch2/catch.hpp>
#include <algorithm>
#include <opencv2/imgproc.hpp>

#include "nonrigid/nonrigid_synth.hpp"
#include "nrslam/volumetric/keyframe_anchors.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {
cv::Mat Texture(int w, int h) {
  cv::Mat noise(h, w, CV_32F);
  cv::RNG rng(7);
  rng.fill(noise, cv::RNG::UNIFORM, 0.0, 1.0);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 2.0);
  cv::normalize(noise, noise, 0, 255, cv::NORM_MINMAX);
  cv::Mat out;
  noise.convertTo(out, CV_8U);
  return out;
}
}  // namespace

TEST_CASE("keyframe anchors carry canonical positions to the current frame", "[nonrigid][anchors]") {
  const CameraIntrinsics K = test::SmallCamera(320, 240);
  const cv::Mat kf = Texture(K.width, K.height);
  const int dx = 6, dy = 4;
  cv::Mat cur;
  const cv::Mat A = (cv::Mat_<double>(2, 3) << 1, 0, dx, 0, 1, dy);
  cv::warpAffine(kf, cur, A, kf.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  const float z = 0.5f;
  const cv::Mat depth(K.height, K.width, CV_32F, cv::Scalar(z));
  const Eigen::Vector3f offset(0.01f, 0.02f, 0.03f);
  std::vector<Eigen::Vector3f> cmap;
  for (int v = 0; v < K.height; ++v)
    for (int u = 0; u < K.width; ++u) cmap.push_back(K.Unproject(u, v, z).cast<float>() + offset);

  KeyframeAnchorOptions o;
  o.max_keyframes = 2;
  auto ka = KeyframeAnchors::Create(o).value();
  for (int i = 0; i < 4; ++i) REQUIRE(ka.AddKeyframe(kf, depth, K, cmap).ok());
  CHECK(ka.num_keyframes() == 2);
  CHECK(ka.keyframe_ids() == std::vector<int>{2, 3});
  auto anchors = ka.Match(cur, depth, K);
  REQUIRE(anchors.ok());
  REQUIRE(anchors->size() >= 40);
  int per_kf[4] = {0, 0, 0, 0};
  std::vector<double> err;
  const Eigen::Vector3f shift(dx * z / static_cast<float>(K.fx), dy * z / static_cast<float>(K.fy), 0.f);
  for (const SparseAnchor& a : *anchors) {
    ++per_kf[a.keyframe];
    err.push_back(((a.target - (a.canonical - offset)) - shift).norm());
  }
  CHECK(per_kf[0] == 0);
  CHECK(per_kf[1] == 0);
  CHECK(per_kf[2] <= 64);
  CHECK(per_kf[3] <= 64);
  std::nth_element(err.begin(), err.begin() + err.size() / 2, err.end());
  CHECK(err[err.size() / 2] < 0.6 * z / K.fx);  // median below ~half a pixel at 0.5 m

  // The cap per pair.
  o.max_per_pair = 5;
  auto k5 = KeyframeAnchors::Create(o).value();
  REQUIRE(k5.AddKeyframe(kf, depth, K, cmap).ok());
  CHECK(k5.Match(cur, depth, K)->size() <= 5);

  // Features detected once (Detect + the FeatureSet overloads) give the same anchors.
  {
    KeyframeAnchorOptions od = o;
    od.max_per_pair = KeyframeAnchorOptions().max_per_pair;  // as for `ka`
    auto kd = KeyframeAnchors::Create(od).value();
    auto fk = kd.Detect(kf, K);
    REQUIRE(fk.ok());
    for (int i = 0; i < 4; ++i) REQUIRE(kd.AddKeyframe(*fk, depth, K, cmap).ok());
    CHECK(kd.keyframe_ids() == ka.keyframe_ids());
    auto fc = kd.Detect(cur, K);
    REQUIRE(fc.ok());
    auto same = kd.Match(*fc, depth, K);
    REQUIRE(same.ok());
    REQUIRE(same->size() == anchors->size());
    for (std::size_t i = 0; i < same->size(); ++i) {
      CHECK((*same)[i].keyframe == (*anchors)[i].keyframe);
      CHECK((*same)[i].canonical == (*anchors)[i].canonical);
      CHECK((*same)[i].target == (*anchors)[i].target);
    }
    CHECK(kd.Detect(cv::Mat(), K).status().code() == StatusCode::kInvalidArgument);
    CHECK(kd.Detect(cv::Mat(10, 10, CV_8UC1, cv::Scalar(0)), K).status().message().find("intrinsics") !=
          std::string::npos);
    CHECK(kd.AddKeyframe(*fk, cv::Mat(), K, cmap).status().code() == StatusCode::kInvalidArgument);
  }

  // Errors.
  CHECK(ka.AddKeyframe(cv::Mat(), depth, K, cmap).status().code() == StatusCode::kInvalidArgument);
  CHECK(ka.AddKeyframe(kf, depth, K, std::vector<Eigen::Vector3f>(3)).status().code() == StatusCode::kInvalidArgument);
  CHECK(ka.Match(kf, cv::Mat(10, 10, CV_32F), K).status().code() == StatusCode::kInvalidArgument);
  KeyframeAnchorOptions bad;
  bad.max_keyframes = 0;
  CHECK(KeyframeAnchors::Create(bad).status().message().find("max_keyframes") != std::string::npos);
  // The canonical map.
  std::vector<Eigen::Vector3f> can = {{1, 2, 3}, {4, 5, 6}};
  std::vector<Eigen::Vector3f> warped = {{0, 0, 0.5f}, {0, 0, 0.4f}};  // same pixel: the nearer wins
  auto cm = MakeCanonicalMap(can, warped, K);
  REQUIRE(cm.ok());
  const std::size_t centre = static_cast<std::size_t>(std::lround(K.cy)) * K.width + static_cast<std::size_t>(std::lround(K.cx));
  CHECK((*cm)[centre] == Eigen::Vector3f(4, 5, 6));
  CHECK(MakeCanonicalMap(can, std::vector<Eigen::Vector3f>(1), K).status().code() == StatusCode::kInvalidArgument);
}
