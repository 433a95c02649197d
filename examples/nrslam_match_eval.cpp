// nrslam_match_eval: EMDQ vs OpenCV USAC_MAGSAC vs plain RANSAC on the same putative matches.
//
//   nrslam_match_eval --image-a A --image-b B (--homography H | --fundamental F) [options]
//       H: 3x3 text mapping A to B (x_B ~ H x_A, the Oxford convention); F: x_B^T F x_A = 0.
//       Runs the feature front end (--features orb|sift|akaze|native-orb, default orb), then the three methods.
//   nrslam_match_eval --pts FILE [--model FILE] [--model-type homography|fundamental] [options]
//       FILE: one match per line "xA yA 1 xB yB 1 label" (magsac_annotated_pairs); the optional GT
//       model uses that dataset's convention: x_A ~ H x_B, or x_A^T F x_B = 0.
//   nrslam_match_eval --synthetic OUTLIER_RATIO [--num N] [--dims 2|3] [--seed S]
//       Synthetic matches (design/EMDQ.md section 5) with generation labels; 3D runs EMDQ only.
//   nrslam_match_eval --sequence DIR --frames I J
//       A frame pair of a sequence with gt/canonical (e.g. nrslam_sim output): features on the left
//       (or colour) images; a match is a GT inlier when the pixel of frame J that sees the same
//       material point as x_A (by GT canonical coordinates) lies within 3 px of x_B. OpenCV's
//       methods fit a fundamental matrix (2 px), the closest rigid model.
// Options: --scale S (EMDQ 2D scale; default from the image size, else the bounding box),
//          --emdq-threshold PX (EMDQ's inlier threshold H; default 0 = EMDQ's own 20 px * scale;
//          negative = the evaluation threshold below), --emdq-decision PX (EMDQ's final decision
//          threshold Hd; default 0 = H; negative = the evaluation threshold), --mask-out FILE, --out-png FILE, --json FILE, --seed S,
//          --emdq-dump FILE (per match: GT label, EMDQ decision, p, e^2 and the refinement's p, e^2, leverage, xA yA xB yB),
//          --emdq-preset default|local-affine|rigid|authors-cpp|authors-matlab (EmdqOptions presets),
//          --emdq-option NAME=VALUE (an EmdqOptions field: r1p_distance_tolerance, r1p_support_radius_px,
//          r1p_support_radius_rel_3d, r1p_min_local_inliers, refine_iterations, refine_neighbours,
//          refine_ridge, refine_require_em, refine_confidence, refine_robust_noise, refine_model (0 affine,
//          1 projective), refine_bandwidth_cap, refine_projective_ridge, refine_robust_sigma,
//          refine_outlier_density_scale, refine_epipolar_confidence, refine_planar_factor,
//          refine_consensus_samples, refine_consensus_confidence, refine_consensus_quantile,
//          min_inliers, threshold_px,
//          kernel_radius_px).
// A match is a GT inlier when its transfer error is < 3 px (homography) or its Sampson distance is
// < 2 px (fundamental). OpenCV's methods use the same threshold, confidence 0.999 and 10000 iterations.
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"
#include "nrslam/features/feature_matcher.hpp"
#include "nrslam/io/sequence.hpp"

namespace {

using nrslam::Emdq;
using nrslam::EmdqOptions;

constexpr double kHomographyThresholdPx = 3.0;
constexpr double kFundamentalThresholdPx = 2.0;
constexpr double kConfidence = 0.999;
constexpr int kMaxIterations = 10000;

struct Args {
  std::string image_a, image_b, homography, fundamental, pts, model, model_type = "homography";
  std::string mask_out, out_png, json, sequence, features = "orb", emdq_dump;
  int frame_i = -1, frame_j = -1;
  double scale = 0;
  double emdq_threshold = 0;  // px; 0 = EMDQ's own 20 px * scale; < 0 = the evaluation threshold (3 or 2 px)
  double emdq_decision = 0;   // px; 0 = H; < 0 = the evaluation threshold (3 or 2 px)
  std::optional<double> synthetic;
  std::vector<std::string> emdq_options;  // --emdq-option NAME=VALUE
  std::string emdq_preset = "default";
  int num = 1000, dims = 2;
  std::uint64_t seed = 0;
};

[[noreturn]] void Fail(const std::string& m, int code = 2) {
  std::fprintf(stderr, "nrslam_match_eval: %s\n", m.c_str());
  std::exit(code);
}

std::optional<cv::Matx33d> ReadMatrix(const std::string& path, std::string* err) {
  std::ifstream f(path);
  if (!f) {
    *err = "cannot open " + path;
    return std::nullopt;
  }
  cv::Matx33d m;
  for (int i = 0; i < 9; ++i)
    if (!(f >> m.val[i]) || !std::isfinite(m.val[i])) {
      *err = path + ": expected 9 finite numbers (a 3x3 matrix), value " + std::to_string(i + 1) + " is missing or bad";
      return std::nullopt;
    }
  return m;
}

struct Method {
  std::string name;
  std::vector<std::uint8_t> mask;
  double ms = 0;
  std::string params;  // JSON object
  std::string error;   // non-empty when the method failed
};

struct Scores {
  double precision = 0, recall = 0, f1 = 0;
  int inliers = 0;
};

Scores Score(const std::vector<std::uint8_t>& gt, const std::vector<std::uint8_t>& m) {
  int tp = 0, fp = 0, fn = 0;
  Scores s;
  for (std::size_t i = 0; i < gt.size(); ++i) {
    s.inliers += m[i];
    tp += m[i] && gt[i];
    fp += m[i] && !gt[i];
    fn += !m[i] && gt[i];
  }
  s.precision = tp + fp ? double(tp) / (tp + fp) : 0.0;
  s.recall = tp + fn ? double(tp) / (tp + fn) : 0.0;
  s.f1 = s.precision + s.recall > 0 ? 2 * s.precision * s.recall / (s.precision + s.recall) : 0.0;
  return s;
}

double SampsonDistance(const cv::Matx33d& F, const cv::Point2d& a, const cv::Point2d& b) {
  // x_b^T F x_a = 0
  const cv::Vec3d xa(a.x, a.y, 1), xb(b.x, b.y, 1);
  const cv::Vec3d Fa = F * xa, Ftb = F.t() * xb;
  const double e = xb.dot(Fa);
  const double den = Fa[0] * Fa[0] + Fa[1] * Fa[1] + Ftb[0] * Ftb[0] + Ftb[1] * Ftb[1];
  return den > 0 ? std::abs(e) / std::sqrt(den) : 1e30;
}

std::string Num(double v) {
  std::ostringstream os;
  os << std::setprecision(10) << v;
  return os.str();
}

}  // namespace

int main(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) Fail(k + " needs a value");
      return argv[++i];
    };
    if (k == "--image-a") a.image_a = next();
    else if (k == "--image-b") a.image_b = next();
    else if (k == "--homography") a.homography = next();
    else if (k == "--fundamental") a.fundamental = next();
    else if (k == "--pts") a.pts = next();
    else if (k == "--model") a.model = next();
    else if (k == "--model-type") a.model_type = next();
    else if (k == "--scale") a.scale = std::atof(next().c_str());
    else if (k == "--emdq-threshold") a.emdq_threshold = std::atof(next().c_str());
    else if (k == "--emdq-decision") a.emdq_decision = std::atof(next().c_str());
    else if (k == "--emdq-option") a.emdq_options.push_back(next());
    else if (k == "--emdq-preset") a.emdq_preset = next();
    else if (k == "--mask-out") a.mask_out = next();
    else if (k == "--emdq-dump") a.emdq_dump = next();
    else if (k == "--out-png") a.out_png = next();
    else if (k == "--json") a.json = next();
    else if (k == "--features") a.features = next();
    else if (k == "--sequence") a.sequence = next();
    else if (k == "--frames") {
      a.frame_i = std::atoi(next().c_str());
      a.frame_j = std::atoi(next().c_str());
    } else if (k == "--synthetic") a.synthetic = std::atof(next().c_str());
    else if (k == "--num") a.num = std::atoi(next().c_str());
    else if (k == "--dims") a.dims = std::atoi(next().c_str());
    else if (k == "--seed") a.seed = std::strtoull(next().c_str(), nullptr, 10);
    else if (k == "--help" || k == "-h") {
      std::printf(
          "usage: nrslam_match_eval --image-a A --image-b B (--homography H | --fundamental F)\n"
          "       nrslam_match_eval --pts FILE [--model FILE] [--model-type homography|fundamental]\n"
          "       nrslam_match_eval --synthetic OUTLIER_RATIO [--num N] [--dims 2|3]\n"
          "       nrslam_match_eval --sequence DIR --frames I J\n"
          "  [--scale S] [--features orb|sift|akaze|native-orb] [--mask-out FILE] [--out-png FILE] [--json FILE] [--seed S]\n"
          "  [--emdq-threshold PX] [--emdq-decision PX] [--emdq-preset default|local-affine|rigid|authors-cpp|authors-matlab]\n"
          "  [--emdq-option NAME=VALUE ...]\n");
      return 0;
    } else Fail("unknown argument '" + k + "' (try --help)");
  }
  if (a.model_type != "homography" && a.model_type != "fundamental")
    Fail("--model-type must be homography or fundamental, got '" + a.model_type + "'");
  if (a.scale < 0 || !std::isfinite(a.scale)) Fail("--scale must be > 0");
  const int modes = (!a.image_a.empty() || !a.image_b.empty() ? 1 : 0);
  if (a.pts.empty() && !a.synthetic && modes == 0 && a.sequence.empty())
    Fail("give --image-a/--image-b, --pts, --synthetic or --sequence (try --help)");
  const bool sequence_mode = !a.sequence.empty();

  // ---- inputs: matches xa/xb, GT labels ----
  std::vector<cv::Point2d> xa, xb;
  std::vector<Eigen::Vector3d> xa3, xb3;  // 3D synthetic only
  std::vector<std::uint8_t> gt;
  bool have_gt = false;
  bool fundamental = a.model_type == "fundamental";
  double threshold = kHomographyThresholdPx;
  cv::Mat img_a, img_b;
  std::string input;
  if (sequence_mode) {
    if (a.frame_i < 0 || a.frame_j < 0 || a.frame_i == a.frame_j) Fail("--sequence needs --frames I J (two different frames >= 0)");
    auto reader = nrslam::io::OpenSequence(a.sequence);
    if (!reader.ok()) Fail(reader.status().ToString(), 1);
    const int nf = (*reader)->info().num_frames;
    if (a.frame_i >= nf || a.frame_j >= nf)
      Fail("--frames " + std::to_string(a.frame_i) + " " + std::to_string(a.frame_j) + ": the sequence has " +
           std::to_string(nf) + " frames", 1);
    auto fi = (*reader)->Read(a.frame_i);
    if (!fi.ok()) Fail(fi.status().ToString(), 1);
    auto fj = (*reader)->Read(a.frame_j);
    if (!fj.ok()) Fail(fj.status().ToString(), 1);
    if (fi->gt_canonical.empty() || fj->gt_canonical.empty())
      Fail(a.sequence + " has no gt/canonical for frames " + std::to_string(a.frame_i) + " and " + std::to_string(a.frame_j), 1);
    img_a = fi->left.empty() ? fi->color : fi->left;
    img_b = fj->left.empty() ? fj->color : fj->left;
    auto ft = nrslam::ParseFeatureType(a.features);
    if (!ft.ok()) Fail(ft.status().message());
    nrslam::FeatureMatcherOptions fo;
    fo.type = *ft;
    auto fm = nrslam::FeatureMatcher::Create(fo);
    if (!fm.ok()) Fail(fm.status().ToString());
    auto m = fm->Match(img_a, img_b);
    if (!m.ok()) Fail(m.status().ToString(), 1);
    const cv::Mat& CA = fi->gt_canonical;
    const cv::Mat& CB = fj->gt_canonical;
    auto valid = [](const cv::Vec3f& c) { return !(c[0] == 0 && c[1] == 0 && c[2] == 0) && std::isfinite(c[0]); };
    for (std::size_t i = 0; i < m->xa.size(); ++i) {
      xa.emplace_back(m->xa[i].x(), m->xa[i].y());
      xb.emplace_back(m->xb[i].x(), m->xb[i].y());
      const int ua = static_cast<int>(std::lround(xa.back().x)), va = static_cast<int>(std::lround(xa.back().y));
      const int ub = static_cast<int>(std::lround(xb.back().x)), vb = static_cast<int>(std::lround(xb.back().y));
      std::uint8_t label = 0;
      if (ua >= 0 && va >= 0 && ua < CA.cols && va < CA.rows && valid(CA.at<cv::Vec3f>(va, ua))) {
        const cv::Vec3f c = CA.at<cv::Vec3f>(va, ua);
        // The pixel of frame J nearest (in canonical coordinates) to the material point, within 6 px of x_B.
        double best = 1e30;
        int bu = -1, bv = -1;
        for (int v = std::max(0, vb - 6); v <= std::min(CB.rows - 1, vb + 6); ++v)
          for (int u = std::max(0, ub - 6); u <= std::min(CB.cols - 1, ub + 6); ++u) {
            const cv::Vec3f& q = CB.at<cv::Vec3f>(v, u);
            if (!valid(q)) continue;
            const double d = cv::norm(q - c);
            if (d < best) { best = d; bu = u; bv = v; }
          }
        if (bu >= 0 && bu > 0 && bv > 0 && bu < CB.cols - 1 && bv < CB.rows - 1) {
          // The material point must really be there: within 1.5 pixel footprints of that pixel.
          const double foot = std::max(cv::norm(CB.at<cv::Vec3f>(bv, bu + 1) - CB.at<cv::Vec3f>(bv, bu - 1)),
                                       cv::norm(CB.at<cv::Vec3f>(bv + 1, bu) - CB.at<cv::Vec3f>(bv - 1, bu))) / 2;
          label = best < 1.5 * foot && std::hypot(bu - xb.back().x, bv - xb.back().y) < kHomographyThresholdPx;
        }
      }
      gt.push_back(label);
    }
    have_gt = true;
    fundamental = true;
    input = a.sequence + " frames " + std::to_string(a.frame_i) + " " + std::to_string(a.frame_j) + " features=" + a.features;
    std::printf("front end: %s, %d / %d features, %zu matches\n", a.features.c_str(), m->num_features_a, m->num_features_b,
                m->xa.size());
  } else if (a.synthetic) {
    nrslam::SyntheticMatchOptions so = a.dims == 3 ? nrslam::SyntheticMatchOptions3D() : nrslam::SyntheticMatchOptions();
    so.num_matches = a.num;
    so.outlier_ratio = *a.synthetic;
    so.seed = a.seed + 1;
    if (a.num < 1 || *a.synthetic < 0 || *a.synthetic > 1 || (a.dims != 2 && a.dims != 3))
      Fail("--synthetic needs a ratio in [0, 1], --num >= 1, --dims 2 or 3");
    const auto m = nrslam::MakeSyntheticMatches(so, a.dims);
    for (std::size_t i = 0; i < m.x1.size(); ++i) {
      xa.emplace_back(m.x1[i].x(), m.x1[i].y());
      xb.emplace_back(m.x2[i].x(), m.x2[i].y());
    }
    xa3 = m.x1;
    xb3 = m.x2;
    gt = m.inlier;
    have_gt = true;
    input = "synthetic" + std::to_string(a.dims) + "d outlier_ratio=" + Num(*a.synthetic) + " n=" + std::to_string(a.num);
  } else if (!a.pts.empty()) {
    std::ifstream f(a.pts);
    if (!f) Fail("cannot open " + a.pts, 1);
    std::string line;
    int ln = 0;
    while (std::getline(f, line)) {
      ++ln;
      if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
      std::istringstream is(line);
      double v[7];
      for (double& x : v)
        if (!(is >> x)) Fail(a.pts + ":" + std::to_string(ln) + ": expected 'xA yA 1 xB yB 1 label'", 1);
      xa.emplace_back(v[0] / v[2], v[1] / v[2]);
      xb.emplace_back(v[3] / v[5], v[4] / v[5]);
    }
    if (!a.model.empty()) {
      std::string err;
      auto M = ReadMatrix(a.model, &err);
      if (!M) Fail(err, 1);
      gt.resize(xa.size());
      for (std::size_t i = 0; i < xa.size(); ++i) {
        if (!fundamental) {
          // x_A ~ H x_B
          const cv::Vec3d p = *M * cv::Vec3d(xb[i].x, xb[i].y, 1);
          const double e = std::hypot(p[0] / p[2] - xa[i].x, p[1] / p[2] - xa[i].y);
          gt[i] = e < kHomographyThresholdPx;
        } else {
          // x_A^T F x_B = 0  <=>  x_B^T F^T x_A = 0
          gt[i] = SampsonDistance(M->t(), xa[i], xb[i]) < kFundamentalThresholdPx;
        }
      }
      have_gt = true;
    }
    input = a.pts;
    if (!a.image_a.empty()) img_a = cv::imread(a.image_a, cv::IMREAD_COLOR);
    if (!a.image_b.empty()) img_b = cv::imread(a.image_b, cv::IMREAD_COLOR);
  } else {
    if (a.image_a.empty() || a.image_b.empty()) Fail("give both --image-a and --image-b");
    if (a.homography.empty() == a.fundamental.empty()) Fail("give exactly one of --homography and --fundamental");
    img_a = cv::imread(a.image_a, cv::IMREAD_COLOR);
    img_b = cv::imread(a.image_b, cv::IMREAD_COLOR);
    if (img_a.empty()) Fail("cannot read image " + a.image_a, 1);
    if (img_b.empty()) Fail("cannot read image " + a.image_b, 1);
    fundamental = !a.fundamental.empty();
    std::string err;
    auto M = ReadMatrix(fundamental ? a.fundamental : a.homography, &err);
    if (!M) Fail(err, 1);
    auto ft = nrslam::ParseFeatureType(a.features);
    if (!ft.ok()) Fail(ft.status().message());
    nrslam::FeatureMatcherOptions fo;
    fo.type = *ft;
    auto fm = nrslam::FeatureMatcher::Create(fo);
    if (!fm.ok()) Fail(fm.status().ToString());
    auto m = fm->Match(img_a, img_b);
    if (!m.ok()) Fail(m.status().ToString(), 1);
    for (std::size_t i = 0; i < m->xa.size(); ++i) {
      xa.emplace_back(m->xa[i].x(), m->xa[i].y());
      xb.emplace_back(m->xb[i].x(), m->xb[i].y());
    }
    gt.resize(xa.size());
    for (std::size_t i = 0; i < xa.size(); ++i) {
      if (!fundamental) {
        const cv::Vec3d p = *M * cv::Vec3d(xa[i].x, xa[i].y, 1);  // x_B ~ H x_A
        gt[i] = std::hypot(p[0] / p[2] - xb[i].x, p[1] / p[2] - xb[i].y) < kHomographyThresholdPx;
      } else {
        gt[i] = SampsonDistance(*M, xa[i], xb[i]) < kFundamentalThresholdPx;
      }
    }
    have_gt = true;
    input = a.image_a + " " + a.image_b + " features=" + a.features;
    std::printf("front end: %s, %d / %d features, %zu matches (ratio-rejected %d, mutual-rejected %d, capped %d)\n",
                a.features.c_str(), m->num_features_a, m->num_features_b, m->xa.size(), m->rejected_ratio,
                m->rejected_mutual, m->capped);
  }
  if (fundamental) threshold = kFundamentalThresholdPx;
  const std::size_t n = xa.size();
  std::printf("input: %s\nmatches: %zu", input.c_str(), n);
  if (have_gt) {
    int g = 0;
    for (auto v : gt) g += v;
    if (sequence_mode)
      std::printf(", GT inliers: %d (GT canonical coordinates, < %g px; OpenCV: fundamental, Sampson < %g px)", g,
                  kHomographyThresholdPx, threshold);
    else
      std::printf(", GT inliers: %d (%s, %s < %g px)", g, fundamental ? "fundamental" : "homography",
                  fundamental ? "Sampson distance" : "transfer error", threshold);
  }
  std::printf("\n");

  std::vector<Method> methods;

  // ---- EMDQ (X1 = image A, X2 = image B; the field maps B into A) ----
  EmdqOptions eo;
  if (a.emdq_preset == "local-affine") eo = EmdqOptions::LocalAffine();
  else if (a.emdq_preset == "rigid") eo = EmdqOptions::Rigid();
  else if (a.emdq_preset == "authors-cpp") eo = EmdqOptions::AuthorsCpp();
  else if (a.emdq_preset == "authors-matlab") eo = EmdqOptions::AuthorsMatlab();
  else if (a.emdq_preset != "default")
    Fail("--emdq-preset must be default, local-affine, rigid, authors-cpp or authors-matlab, got '" + a.emdq_preset + "'");
  eo.seed = a.seed;
  eo.scale = a.scale;
  if (!img_a.empty()) {
    eo.image_width = img_a.cols;
    eo.image_height = img_a.rows;
  } else if (a.synthetic && a.dims == 2) {
    eo.image_width = 800;
    eo.image_height = 600;
  }
  // EMDQ's inlier threshold H: by default its own 20 px * scale (the authors' value); --emdq-threshold
  // sets it in pixels (< 0: the evaluation threshold). The kernel radius stays 80 px * scale.
  const double emdq_h = a.emdq_threshold < 0 ? threshold : a.emdq_threshold;
  std::optional<double> fixed_h;
  if (emdq_h > 0) fixed_h = emdq_h;
  // Pixel values are converted to scale-1 options with the scale Emdq will use.
  auto resolved_scale = [&]() {
    double s = eo.scale;
    if (!(s > 0)) {
      if (eo.image_width > 0)
        s = 0.5 * (eo.image_width / eo.scale_ref_width + eo.image_height / eo.scale_ref_height);
      else {
        double lx = 1e300, hx = -1e300, ly = 1e300, hy = -1e300;
        for (const auto* v : {&xa, &xb})
          for (const auto& p : *v) {
            lx = std::min(lx, p.x);
            hx = std::max(hx, p.x);
            ly = std::min(ly, p.y);
            hy = std::max(hy, p.y);
          }
        s = 0.5 * ((hx - lx) / eo.scale_ref_width + (hy - ly) / eo.scale_ref_height);
      }
    }
    return s;
  };
  if (fixed_h) {  // H = threshold_px * scale
    const double s = resolved_scale();
    if (s > 0) eo.threshold_px = *fixed_h / s;
  }
  // --emdq-decision PX: the final decision threshold Hd in pixels (< 0: the evaluation threshold).
  const double emdq_hd = a.emdq_decision < 0 ? threshold : a.emdq_decision;
  if (emdq_hd > 0) {
    const double s = resolved_scale();
    if (s > 0) eo.decision_threshold_px = emdq_hd / s;
  }
  // --emdq-option NAME=VALUE: EmdqOptions fields of the R1P support window and the decision stage.
  for (const std::string& kv : a.emdq_options) {
    const auto eq = kv.find('=');
    if (eq == std::string::npos) Fail("--emdq-option needs NAME=VALUE, got '" + kv + "'");
    const std::string name = kv.substr(0, eq);
    char* end = nullptr;
    const double v = std::strtod(kv.c_str() + eq + 1, &end);
    if (end == kv.c_str() + eq + 1 || *end != 0) Fail("--emdq-option " + name + ": '" + kv.substr(eq + 1) + "' is not a number");
    if (name == "r1p_support_radius_px") eo.r1p_support_radius_px = v;
    else if (name == "r1p_support_radius_rel_3d") eo.r1p_support_radius_rel_3d = v;
    else if (name == "r1p_min_local_inliers") eo.r1p_min_local_inliers = static_cast<int>(v);
    else if (name == "r1p_distance_tolerance") eo.r1p_distance_tolerance = v;
    else if (name == "refine_iterations") eo.refine_iterations = static_cast<int>(v);
    else if (name == "refine_neighbours") eo.refine_neighbours = static_cast<int>(v);
    else if (name == "refine_ridge") eo.refine_ridge = v;
    else if (name == "refine_require_em") eo.refine_require_em = v != 0;
    else if (name == "refine_confidence") eo.refine_confidence = v;
    else if (name == "refine_robust_noise") eo.refine_robust_noise = v != 0;
    else if (name == "refine_model") eo.refine_model = v != 0 ? nrslam::EmdqRefineModel::kProjective : nrslam::EmdqRefineModel::kAffine;
    else if (name == "refine_bandwidth_cap") eo.refine_bandwidth_cap = v;
    else if (name == "refine_robust_sigma") eo.refine_robust_sigma = v != 0;
    else if (name == "refine_outlier_density_scale") eo.refine_outlier_density_scale = v;
    else if (name == "refine_epipolar_confidence") eo.refine_epipolar_confidence = v;
    else if (name == "refine_planar_factor") eo.refine_planar_factor = v;
    else if (name == "refine_projective_ridge") eo.refine_projective_ridge = v;
    else if (name == "refine_consensus_samples") eo.refine_consensus_samples = static_cast<int>(v);
    else if (name == "refine_consensus_confidence") eo.refine_consensus_confidence = v;
    else if (name == "refine_consensus_quantile") eo.refine_consensus_quantile = v;
    else if (name == "min_inliers") eo.min_inliers = static_cast<int>(v);
    else if (name == "threshold_px") eo.threshold_px = v;
    else if (name == "kernel_radius_px") eo.kernel_radius_px = v;
    else Fail("--emdq-option: unknown option '" + name + "'");
  }
  auto emdq = Emdq::Create(nrslam::Context::Cpu(), eo);
  if (!emdq.ok()) Fail(emdq.status().ToString());
  Method me{"emdq", std::vector<std::uint8_t>(n, 0), 0.0, "", ""};
  nrslam::Expected<nrslam::EmdqResult> er = nrslam::InvalidArgument("not run");
  {
    std::vector<Eigen::Vector2d> p1(n), p2(n);
    for (std::size_t i = 0; i < n; ++i) {
      p1[i] = {xa[i].x, xa[i].y};
      p2[i] = {xb[i].x, xb[i].y};
    }
    // ms of every method is the second of two identical runs (the first warms thread pools).
    er = a.synthetic && a.dims == 3 ? emdq->Compute3D(xa3, xb3) : emdq->Compute2D(p1, p2);
    const auto t0 = std::chrono::steady_clock::now();
    er = a.synthetic && a.dims == 3 ? emdq->Compute3D(xa3, xb3) : emdq->Compute2D(p1, p2);
    me.ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    if (er.ok()) me.mask = er->inlier;
    else me.error = er.status().ToString();
    std::ostringstream ps;
    ps << "{\"scale\": " << (er.ok() ? Num(er->scale) : "null") << ", \"threshold\": "
       << (er.ok() ? Num(er->threshold) : "null") << ", \"kernel_radius\": " << (er.ok() ? Num(er->kernel_radius) : "null")
       << ", \"neighbours\": " << eo.neighbours << ", \"min_inliers\": " << eo.min_inliers
       << ", \"max_iterations\": " << eo.max_iterations << ", \"normaliser\": \"" << nrslam::ToString(eo.normaliser)
       << "\", \"align_signs\": " << (eo.align_signs ? "true" : "false") << ", \"seed\": " << eo.seed
       << ", \"iterations\": " << (er.ok() ? er->iterations : 0) << ", \"r1p_trials\": " << (er.ok() ? er->r1p_trials : 0)
       << ", \"preset\": \"" << a.emdq_preset << "\", \"r1p_distance_tolerance\": " << eo.r1p_distance_tolerance
       << ", \"r1p_support_radius_px\": " << eo.r1p_support_radius_px << ", \"refine_iterations\": " << eo.refine_iterations
       << ", \"refine_model\": \"" << nrslam::ToString(eo.refine_model) << "\", \"refine_bandwidth_cap\": "
       << eo.refine_bandwidth_cap << ", \"epipolar_readmitted\": " << (er.ok() ? er->epipolar_readmitted : 0)
       << ", \"refine_iterations_run\": " << (er.ok() ? er->refine_iterations : 0)
       << ", \"threads\": " << emdq->context().num_threads() << (me.error.empty() ? "" : ", \"error\": \"" + me.error + "\"")
       << "}";
    me.params = ps.str();
  }
  methods.push_back(me);
  // --emdq-dump FILE: per match "gt inlier p error2 refined_p refined_error2 refined_leverage" and a
  // header line with the noise variance of the refinement's test.
  if (!a.emdq_dump.empty() && er.ok()) {
    std::ofstream f(a.emdq_dump);
    f << "# threshold " << er->threshold << " refined_noise_sigma2 " << er->refined_noise_sigma2 << " refined_sigma2 "
      << er->refined_sigma2 << "\n";
    const bool refined = !er->refined_p.empty();
    for (std::size_t i = 0; i < n; ++i)
      f << (have_gt ? int(gt[i]) : -1) << " " << int(er->inlier[i]) << " " << er->p[i] << " " << er->error2[i] << " "
        << (refined ? er->refined_p[i] : 0.0) << " " << (refined ? er->refined_error2[i] : 0.0) << " "
        << (refined ? er->refined_leverage[i] : 0.0) << " " << xa[i].x << " " << xa[i].y << " " << xb[i].x << " " << xb[i].y << "\n";
    if (!f) Fail("cannot write " + a.emdq_dump, 1);
  }

  // ---- OpenCV USAC_MAGSAC and RANSAC on the same matches ----
  if (!(a.synthetic && a.dims == 3)) {
    std::vector<cv::Point2f> fa(n), fb(n);
    for (std::size_t i = 0; i < n; ++i) {
      fa[i] = cv::Point2f(static_cast<float>(xa[i].x), static_cast<float>(xa[i].y));
      fb[i] = cv::Point2f(static_cast<float>(xb[i].x), static_cast<float>(xb[i].y));
    }
    for (const auto& [name, method] : {std::pair<std::string, int>{"magsac", cv::USAC_MAGSAC}, {"ransac", cv::RANSAC}}) {
      Method mm{name, std::vector<std::uint8_t>(n, 0), 0.0, "", ""};
      cv::Mat mask;
      std::chrono::steady_clock::time_point t0;
      try {
        for (int run = 0; run < 2; ++run) {
        t0 = std::chrono::steady_clock::now();
        if (n >= (fundamental ? 8u : 4u)) {
          if (fundamental)
            cv::findFundamentalMat(fa, fb, method, threshold, kConfidence, kMaxIterations, mask);
          else
            cv::findHomography(fa, fb, method, threshold, mask, kMaxIterations, kConfidence);
        }
        }
      } catch (const cv::Exception& ex) {
        mm.error = ex.what();
      }
      mm.ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
      if (!mask.empty())
        for (std::size_t i = 0; i < n; ++i) mm.mask[i] = mask.at<std::uint8_t>(static_cast<int>(i)) != 0;
      std::ostringstream ps;
      ps << "{\"model\": \"" << (fundamental ? "fundamental" : "homography") << "\", \"threshold_px\": " << threshold
         << ", \"confidence\": " << kConfidence << ", \"max_iterations\": " << kMaxIterations << "}";
      mm.params = ps.str();
      methods.push_back(mm);
    }
  }

  // ---- report ----
  std::printf("%-8s %9s %9s %9s %8s %10s\n", "method", "precision", "recall", "f1", "inliers", "ms");
  std::ostringstream js;
  js << "[\n";
  for (std::size_t k = 0; k < methods.size(); ++k) {
    const Method& m = methods[k];
    const Scores s = have_gt ? Score(gt, m.mask) : Scores{};
    int inl = 0;
    for (auto v : m.mask) inl += v;
    if (have_gt)
      std::printf("%-8s %9.4f %9.4f %9.4f %8d %10.3f%s\n", m.name.c_str(), s.precision, s.recall, s.f1, inl, m.ms,
                  m.error.empty() ? "" : ("  (" + m.error + ")").c_str());
    else
      std::printf("%-8s %9s %9s %9s %8d %10.3f\n", m.name.c_str(), "-", "-", "-", inl, m.ms);
    std::printf("         params %s\n", m.params.c_str());
    js << "  {\"method\": \"" << m.name << "\", \"precision\": " << (have_gt ? Num(s.precision) : "null")
       << ", \"recall\": " << (have_gt ? Num(s.recall) : "null") << ", \"f1\": " << (have_gt ? Num(s.f1) : "null")
       << ", \"inliers\": " << inl << ", \"ms\": " << Num(m.ms) << ", \"params\": " << m.params << "}"
       << (k + 1 < methods.size() ? ",\n" : "\n");
  }
  js << "]\n";
  if (!a.json.empty()) {
    std::ofstream f(a.json);
    if (!(f << js.str())) Fail("cannot write " + a.json, 1);
  }
  if (!a.mask_out.empty()) {
    std::ofstream f(a.mask_out);
    for (std::size_t k = 0; k < methods.size(); ++k) f << methods[k].name << (k + 1 < methods.size() ? " " : "\n");
    for (std::size_t i = 0; i < n; ++i)
      for (std::size_t k = 0; k < methods.size(); ++k)
        f << int(methods[k].mask[i]) << (k + 1 < methods.size() ? " " : "\n");
    if (!f) Fail("cannot write " + a.mask_out, 1);
  }
  if (!a.out_png.empty()) {
    if (img_a.empty() || img_b.empty()) Fail("--out-png needs both images (--image-a/--image-b)", 1);
    cv::Mat canvas(std::max(img_a.rows, img_b.rows), img_a.cols + img_b.cols, CV_8UC3, cv::Scalar(0, 0, 0));
    img_a.copyTo(canvas(cv::Rect(0, 0, img_a.cols, img_a.rows)));
    img_b.copyTo(canvas(cv::Rect(img_a.cols, 0, img_b.cols, img_b.rows)));
    const cv::Point2d off(img_a.cols, 0);
    for (std::size_t i = 0; i < n; ++i) {
      const cv::Scalar col = methods[0].mask[i] ? cv::Scalar(0, 200, 0) : cv::Scalar(0, 0, 230);
      cv::line(canvas, xa[i], xb[i] + off, col, 1, cv::LINE_AA);
    }
    // Deformation field: a grid in image B mapped into image A, drawn where its uncertainty is < 20^2 px^2.
    if (er.ok()) {
      const int step = 40;
      std::vector<Eigen::Vector2d> q;
      const int gx = img_b.cols / step + 1, gy = img_b.rows / step + 1;
      for (int y = 0; y < gy; ++y)
        for (int x = 0; x < gx; ++x) q.emplace_back(x * step, y * step);
      auto f = emdq->EvaluateField2D(q);
      if (f.ok()) {
        auto pt = [&](int x, int y) { return cv::Point2d((*f)[y * gx + x].x_mapped.x(), (*f)[y * gx + x].x_mapped.y()); };
        auto ok = [&](int x, int y) { return (*f)[y * gx + x].uncertainty < 400.0; };
        for (int y = 0; y < gy; ++y)
          for (int x = 0; x < gx; ++x) {
            if (x + 1 < gx && ok(x, y) && ok(x + 1, y)) cv::line(canvas, pt(x, y), pt(x + 1, y), cv::Scalar(255, 200, 0), 1, cv::LINE_AA);
            if (y + 1 < gy && ok(x, y) && ok(x, y + 1)) cv::line(canvas, pt(x, y), pt(x, y + 1), cv::Scalar(255, 200, 0), 1, cv::LINE_AA);
          }
      }
    }
    if (!cv::imwrite(a.out_png, canvas)) Fail("cannot write " + a.out_png, 1);
  }
  return methods[0].error.empty() ? 0 : 3;
}
