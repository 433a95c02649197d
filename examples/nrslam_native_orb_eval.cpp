// nrslam_native_orb_eval: the native ORB (CPU backend) against OpenCV's ORB on the shared image
// pairs with ground truth, through the same FeatureMatcher matching (ratio 0.8, mutual check,
// 500 matches cap, 1500 features):
//   oxford_affine_graf     img1 -> img2, img3, img4 with the GT homographies (x_N ~ H x_1);
//   magsac_annotated_pairs homography/adam, boat, city (the model maps B to A: x_A ~ H x_B);
//   middlebury2003         cones, teddy: left im2 -> right im6 with GT disparity disp2 / 4.
// Per detector and pair: keypoints, repeatability (share of the A keypoints that land inside B
// whose GT transfer has a B keypoint within 3 px), matches, correct matches (GT transfer error
// < 3 px) and the inlier ratio; markdown table on stdout.
//   nrslam_native_orb_eval [DATA_DIR]   (default: NRSLAM_DATA_DIR or ../shared/data)
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <opencv2/imgcodecs.hpp>
#include <optional>
#include <string>
#include <vector>

#include "nrslam/nrslam.hpp"

namespace {

using Transfer = std::function<std::optional<cv::Point2d>(double, double)>;

struct Pair {
  std::string name;
  cv::Mat a, b;
  Transfer t;  // A pixel -> B pixel (nullopt: unknown)
};

std::optional<cv::Matx33d> ReadH(const std::string& path) {
  std::ifstream f(path);
  cv::Matx33d H;
  for (int i = 0; i < 9; ++i)
    if (!(f >> H.val[i])) return std::nullopt;
  return H;
}

Transfer ByHomography(const cv::Matx33d& H) {
  return [H](double x, double y) -> std::optional<cv::Point2d> {
    const cv::Vec3d p = H * cv::Vec3d(x, y, 1);
    if (std::fabs(p[2]) < 1e-12) return std::nullopt;
    return cv::Point2d(p[0] / p[2], p[1] / p[2]);
  };
}

struct Row {
  int na = 0, nb = 0;
  double repeat = 0;
  int matches = 0, correct = 0;
  double ms = 0;
};

Row Evaluate(const nrslam::FeatureMatcher& fm, const Pair& p) {
  Row r;
  const auto t0 = std::chrono::steady_clock::now();
  auto sa = fm.Detect(p.a);
  auto sb = fm.Detect(p.b);
  const auto t1 = std::chrono::steady_clock::now();
  if (!sa.ok() || !sb.ok()) {
    std::fprintf(stderr, "detect failed: %s\n", (sa.ok() ? sb.status() : sa.status()).ToString().c_str());
    std::exit(1);
  }
  r.ms = std::chrono::duration<double, std::milli>(t1 - t0).count() / 2;
  auto m = fm.Match(*sa, *sb);
  if (!m.ok()) std::exit(1);
  r.na = static_cast<int>(sa->keypoints.size());
  r.nb = static_cast<int>(sb->keypoints.size());
  int visible = 0, repeated = 0;
  const double margin = 16;
  for (const auto& k : sa->keypoints) {
    auto q = p.t(k.pt.x, k.pt.y);
    if (!q || q->x < margin || q->y < margin || q->x >= p.b.cols - margin || q->y >= p.b.rows - margin) continue;
    ++visible;
    for (const auto& kb : sb->keypoints)
      if (std::hypot(kb.pt.x - q->x, kb.pt.y - q->y) < 3.0) {
        ++repeated;
        break;
      }
  }
  r.repeat = visible > 0 ? static_cast<double>(repeated) / visible : 0;
  r.matches = static_cast<int>(m->xa.size());
  for (std::size_t i = 0; i < m->xa.size(); ++i) {
    auto q = p.t(m->xa[i].x(), m->xa[i].y());
    if (q && std::hypot(q->x - m->xb[i].x(), q->y - m->xb[i].y()) < 3.0) ++r.correct;
  }
  return r;
}

}  // namespace

int main(int argc, char** argv) {
  std::string dir = argc > 1 ? argv[1] : (std::getenv("NRSLAM_DATA_DIR") ? std::getenv("NRSLAM_DATA_DIR") : "../shared/data");
  std::vector<Pair> pairs;
  const std::string graf = dir + "/oxford_affine_graf/";
  for (int n = 2; n <= 4; ++n) {
    auto H = ReadH(graf + "H1to" + std::to_string(n) + "p");
    cv::Mat a = cv::imread(graf + "img1.png", cv::IMREAD_GRAYSCALE), b = cv::imread(graf + "img" + std::to_string(n) + ".png", cv::IMREAD_GRAYSCALE);
    if (H && !a.empty() && !b.empty()) pairs.push_back({"graf 1-" + std::to_string(n), a, b, ByHomography(*H)});
  }
  const std::string mh = dir + "/magsac_annotated_pairs/homography/";
  for (const char* name : {"adam", "boat", "city"}) {
    auto H = ReadH(mh + name + "_model.txt");
    cv::Mat a = cv::imread(mh + name + "A.png", cv::IMREAD_GRAYSCALE), b = cv::imread(mh + name + "B.png", cv::IMREAD_GRAYSCALE);
    if (a.empty()) a = cv::imread(mh + name + "A.jpg", cv::IMREAD_GRAYSCALE);
    if (b.empty()) b = cv::imread(mh + name + "B.jpg", cv::IMREAD_GRAYSCALE);
    if (H && !a.empty() && !b.empty()) pairs.push_back({std::string("magsac ") + name, a, b, ByHomography(H->inv())});
  }
  const std::string mb = dir + "/middlebury2003_cones_teddy_Q/";
  for (const char* name : {"cones", "teddy"}) {
    cv::Mat a = cv::imread(mb + name + "/im2.png", cv::IMREAD_GRAYSCALE), b = cv::imread(mb + name + "/im6.png", cv::IMREAD_GRAYSCALE);
    cv::Mat d = cv::imread(mb + name + "/disp2.pgm", cv::IMREAD_UNCHANGED);
    if (a.empty() || b.empty() || d.empty() || d.type() != CV_8U) continue;
    pairs.push_back({std::string("middlebury ") + name, a, b, [d](double x, double y) -> std::optional<cv::Point2d> {
                       const int u = static_cast<int>(std::lround(x)), v = static_cast<int>(std::lround(y));
                       if (u < 0 || v < 0 || u >= d.cols || v >= d.rows || d.at<std::uint8_t>(v, u) == 0) return std::nullopt;
                       return cv::Point2d(x - d.at<std::uint8_t>(v, u) / 4.0, y);
                     }});
  }
  if (pairs.empty()) {
    std::fprintf(stderr, "no data under %s\n", dir.c_str());
    return 1;
  }
  struct Method {
    std::string name;
    nrslam::FeatureMatcherOptions o;
  };
  std::vector<Method> methods;
  methods.push_back({"opencv-orb", {}});
  nrslam::FeatureMatcherOptions n;
  n.type = nrslam::FeatureType::kNativeOrb;
  methods.push_back({"native-orb", n});
  n.native.num_levels = 8;
  n.native.scale_factor = 1.2;
  methods.push_back({"native-orb 8x1.2", n});
  const nrslam::Context cpu = nrslam::Context::Cpu();
  std::printf("| pair | method | kp A | kp B | repeat. @3px | matches | correct | inlier ratio | ms/frame |\n");
  std::printf("|---|---|---|---|---|---|---|---|---|\n");
  for (const Pair& p : pairs)
    for (const Method& m : methods) {
      auto fm = nrslam::FeatureMatcher::Create(cpu, m.o);
      if (!fm.ok()) return 1;
      Evaluate(*fm, p);  // warm-up
      const Row r = Evaluate(*fm, p);
      std::printf("| %s | %s | %d | %d | %.3f | %d | %d | %.3f | %.1f |\n", p.name.c_str(), m.name.c_str(), r.na, r.nb,
                  r.repeat, r.matches, r.correct, r.matches ? static_cast<double>(r.correct) / r.matches : 0.0, r.ms);
    }
  return 0;
}
