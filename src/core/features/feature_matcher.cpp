#include "nrslam/features/feature_matcher.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstring>
#include <numeric>
#include <opencv2/features2d.hpp>
#include <opencv2/imgproc.hpp>
#include <string>

#include "backends/native_orb_ops.hpp"
#include "validate.hpp"

namespace nrslam {

std::string_view ToString(FeatureType t) {
  switch (t) {
    case FeatureType::kOrb: return "orb";
    case FeatureType::kSift: return "sift";
    case FeatureType::kAkaze: return "akaze";
    case FeatureType::kNativeOrb: return "native-orb";
  }
  return "unknown";
}

Expected<FeatureType> ParseFeatureType(std::string_view text) {
  std::string s(text);
  for (char& c : s) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  if (s == "orb") return FeatureType::kOrb;
  if (s == "sift") return FeatureType::kSift;
  if (s == "akaze") return FeatureType::kAkaze;
  if (s == "native-orb" || s == "native_orb") return FeatureType::kNativeOrb;
  return InvalidArgument("unknown feature type '" + std::string(text) +
                         "' (expected orb, sift, akaze or native-orb)");
}

Status FeatureMatcherOptions::Validate() const {
  constexpr const char* kOwner = "FeatureMatcherOptions";
  NRSLAM_OPTION_GE(kOwner, max_features, 1);
  NRSLAM_OPTION_GE(kOwner, max_matches, 1);
  NRSLAM_OPTION_GT(kOwner, ratio, 0);
  NRSLAM_OPTION_LE(kOwner, ratio, 1);
  NRSLAM_CHECK_OPTION(kOwner, grid_cols, grid_cols >= 0 && (grid_cols == 0) == (grid_rows == 0),
                      ">= 0, and 0 exactly when grid_rows is 0");
  NRSLAM_CHECK_OPTION(kOwner, grid_rows, grid_rows >= 0 && grid_rows <= 64 && grid_cols <= 64, "in [0, 64]");
  if (type == FeatureType::kNativeOrb || cuda_type == FeatureType::kNativeOrb) {
    NativeOrbOptions n = native;
    n.max_features = max_features;
    n.grid_cols = grid_cols;
    n.grid_rows = grid_rows;
    Status s = n.Validate();
    if (!s.ok()) return s.Prepend("FeatureMatcherOptions.native");
  }
  return Status::Ok();
}

FeatureType ResolveFeatureType(const FeatureMatcherOptions& o, const Context& ctx) {
  return ctx.is_cuda() && o.cuda_type ? *o.cuda_type : o.type;
}

Expected<FeatureMatcher> FeatureMatcher::Create(const FeatureMatcherOptions& options) {
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  if (options.type == FeatureType::kNativeOrb) return Create(Context::Cpu(), options);
  FeatureMatcher m;
  m.options_ = options;
  m.host_ = Context::Cpu();
  return m;
}

Expected<FeatureMatcher> FeatureMatcher::Create(const Context& ctx, const FeatureMatcherOptions& options) {
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  FeatureMatcher m;
  m.options_ = options;
  m.options_.type = ResolveFeatureType(options, ctx);
  m.host_ = ctx.is_cuda() ? Context::Cpu(ctx.num_threads()) : ctx;
  if (m.options_.type == FeatureType::kNativeOrb) {
    NativeOrbOptions n = options.native;
    n.max_features = options.max_features;
    n.grid_cols = options.grid_cols;
    n.grid_rows = options.grid_rows;
    auto orb = NativeOrb::Create(ctx, n);
    if (!orb.ok()) return orb.status().Prepend("FeatureMatcher::Create");
    m.native_ = std::make_shared<const NativeOrb>(std::move(orb).value());
  }
  return m;
}

namespace bo = backends::orb;

namespace {

Status CheckImage(const cv::Mat& im, const char* name, const char* where = "FeatureMatcher::Match") {
  const std::string what = std::string(where) + ": image" + (*name ? std::string(" ") + name : std::string());
  if (im.empty()) return InvalidArgument(what + " is empty");
  if (im.depth() != CV_8U || (im.channels() != 1 && im.channels() != 3))
    return InvalidArgument(what +
                           " must be 8-bit gray or BGR, got type " + std::to_string(im.type()));
  return Status::Ok();
}

void DetectImpl(const FeatureMatcherOptions& o, const cv::Mat& gray, std::vector<cv::KeyPoint>& kp, cv::Mat& desc) {
  const bool grid = o.grid_cols > 0 && o.grid_rows > 0;
  const int ask = grid ? 4 * o.max_features : o.max_features;
  cv::Ptr<cv::Feature2D> f;
  switch (o.type) {
    case FeatureType::kOrb:
      f = grid ? cv::ORB::create(ask, 1.2f, 8, 31, 0, 2, cv::ORB::HARRIS_SCORE, 31, 7) : cv::ORB::create(ask);
      break;
    case FeatureType::kSift: f = cv::SIFT::create(ask); break;
    case FeatureType::kAkaze: f = cv::AKAZE::create(); break;
    case FeatureType::kNativeOrb: f = cv::ORB::create(ask); break;  // not reached (native_ handles it)
  }
  f->detect(gray, kp);
  if (grid && !kp.empty()) {
    // Strongest keypoints per cell.
    const int cells = o.grid_cols * o.grid_rows;
    const int per_cell = std::max(1, o.max_features / cells);
    std::vector<std::vector<cv::KeyPoint>> bins(cells);
    for (const auto& k : kp) {
      const int cx = std::clamp(static_cast<int>(k.pt.x * o.grid_cols / gray.cols), 0, o.grid_cols - 1);
      const int cy = std::clamp(static_cast<int>(k.pt.y * o.grid_rows / gray.rows), 0, o.grid_rows - 1);
      bins[cy * o.grid_cols + cx].push_back(k);
    }
    kp.clear();
    for (auto& b : bins) {
      if (static_cast<int>(b.size()) > per_cell) cv::KeyPointsFilter::retainBest(b, per_cell);
      if (static_cast<int>(b.size()) > per_cell) b.resize(per_cell);
      kp.insert(kp.end(), b.begin(), b.end());
    }
  }
  if (static_cast<int>(kp.size()) > o.max_features) cv::KeyPointsFilter::retainBest(kp, o.max_features);
  if (static_cast<int>(kp.size()) > o.max_features) kp.resize(o.max_features);
  f->compute(gray, kp, desc);
}

}  // namespace

Expected<FeatureSet> FeatureMatcher::Detect(const cv::Mat& image) const {
  NRSLAM_RETURN_IF_ERROR(CheckImage(image, "", "FeatureMatcher::Detect"));
  cv::Mat g;
  if (image.channels() == 3) cv::cvtColor(image, g, cv::COLOR_BGR2GRAY); else g = image;
  FeatureSet fs;
  if (native_) {
    auto nf = native_->Detect(g);
    if (!nf.ok()) return nf.status();
    fs.backend = nf->backend;
    fs.keypoints.reserve(nf->keypoints.size());
    for (const NativeOrbKeypoint& k : nf->keypoints)
      fs.keypoints.emplace_back(cv::Point2f(k.x, k.y), k.size, k.angle_deg, k.response, k.level);
    fs.descriptors.create(static_cast<int>(nf->descriptors.size()), 32, CV_8U);
    if (!nf->descriptors.empty())
      std::memcpy(fs.descriptors.data, nf->descriptors.data(), nf->descriptors.size() * 32);
    fs.native = std::make_shared<const NativeOrbFeatures>(std::move(nf).value());
    return fs;
  }
  DetectImpl(options_, g, fs.keypoints, fs.descriptors);
  return fs;
}

Expected<FeatureMatches> FeatureMatcher::Match(const cv::Mat& image_a, const cv::Mat& image_b) const {
  NRSLAM_RETURN_IF_ERROR(CheckImage(image_a, "A"));
  NRSLAM_RETURN_IF_ERROR(CheckImage(image_b, "B"));
  auto a = Detect(image_a);
  if (!a.ok()) return a.status();
  auto b = Detect(image_b);
  if (!b.ok()) return b.status();
  return Match(*a, *b);
}

Expected<FeatureMatches> FeatureMatcher::Match(const FeatureSet& a, const FeatureSet& b) const {
  const auto& ka = a.keypoints;
  const auto& kb = b.keypoints;
  const cv::Mat& da = a.descriptors;
  const cv::Mat& db = b.descriptors;
  if (!da.empty() && !db.empty() && (da.type() != db.type() || da.cols != db.cols))
    return InvalidArgument("FeatureMatcher::Match: the two feature sets have different descriptor types");
  if ((!da.empty() && static_cast<std::size_t>(da.rows) != ka.size()) ||
      (!db.empty() && static_cast<std::size_t>(db.rows) != kb.size()))
    return InvalidArgument("FeatureMatcher::Match: descriptor rows do not match the keypoint count");
  FeatureMatches out;
  out.num_features_a = static_cast<int>(ka.size());
  out.num_features_b = static_cast<int>(kb.size());
  if (native_ && a.native && b.native && a.native->keypoints.size() == ka.size() &&
      b.native->keypoints.size() == kb.size()) {
    NativeOrbMatchOptions mo;
    mo.max_matches = options_.max_matches;
    mo.ratio = options_.ratio;
    mo.mutual_check = options_.mutual_check;
    auto nm = native_->Match(*a.native, *b.native, mo);
    if (!nm.ok()) return nm.status().Prepend("FeatureMatcher::Match");
    out.backend = nm->backend;
    out.rejected_ratio = nm->rejected_ratio;
    out.rejected_mutual = nm->rejected_mutual;
    out.capped = nm->capped;
    for (std::size_t i = 0; i < nm->index_a.size(); ++i) {
      const int ia = nm->index_a[i], ib = nm->index_b[i];
      out.xa.emplace_back(ka[ia].pt.x, ka[ia].pt.y);
      out.xb.emplace_back(kb[ib].pt.x, kb[ib].pt.y);
      out.distance.push_back(static_cast<float>(nm->distance[i]));
      out.index_a.push_back(ia);
      out.index_b.push_back(ib);
    }
    return out;
  }
  if (ka.size() < 2 || kb.size() < 2 || da.empty() || db.empty()) return out;
  if (da.type() == CV_8U && da.cols == 32) {
    // 256-bit binary descriptors (ORB): the native matcher's exhaustive popcount search on the host
    // (TBB), with the same rule as the OpenCV path below (ratio test on the two nearest, mutual
    // check, smallest distances kept, ties to the lower index); several times faster than
    // cv::BFMatcher (docs/features.md).
    const int na = da.rows, nb = db.rows;
    std::vector<bo::Descriptor> a_d(na), b_d(nb);
    for (int i = 0; i < na; ++i) std::memcpy(a_d[i].data(), da.ptr(i), 32);
    for (int i = 0; i < nb; ++i) std::memcpy(b_d[i].data(), db.ptr(i), 32);
    std::vector<bo::BestMatch> ab(na), ba(options_.mutual_check ? nb : 0);
    const Context host = host_.valid() ? host_ : Context::Cpu();
    NRSLAM_RETURN_IF_ERROR(bo::cpu::Match(host, a_d.data(), na, b_d.data(), nb, ab.data(),
                                          options_.mutual_check ? ba.data() : nullptr));
    NativeOrbMatchOptions mo;
    mo.max_matches = options_.max_matches;
    mo.ratio = options_.ratio;
    mo.mutual_check = options_.mutual_check;
    const NativeOrbMatches nm = bo::FilterBestMatches(ab.data(), na, options_.mutual_check ? ba.data() : nullptr, mo);
    out.rejected_ratio = nm.rejected_ratio;
    out.rejected_mutual = nm.rejected_mutual;
    out.capped = nm.capped;
    for (std::size_t i = 0; i < nm.index_a.size(); ++i) {
      const int ia = nm.index_a[i], ib = nm.index_b[i];
      out.xa.emplace_back(ka[ia].pt.x, ka[ia].pt.y);
      out.xb.emplace_back(kb[ib].pt.x, kb[ib].pt.y);
      out.distance.push_back(static_cast<float>(nm.distance[i]));
      out.index_a.push_back(ia);
      out.index_b.push_back(ib);
    }
    return out;
  }
  const int norm = da.type() == CV_8U ? cv::NORM_HAMMING : cv::NORM_L2;
  cv::BFMatcher bf(norm, false);
  std::vector<std::vector<cv::DMatch>> ab, ba;
  bf.knnMatch(da, db, ab, 2);
  if (options_.mutual_check) bf.knnMatch(db, da, ba, 1);
  std::vector<cv::DMatch> kept;
  for (const auto& m : ab) {
    if (m.empty()) continue;
    if (options_.ratio < 1 && m.size() >= 2 && !(m[0].distance < options_.ratio * m[1].distance)) {
      ++out.rejected_ratio;
      continue;
    }
    if (options_.mutual_check) {
      const auto& back = ba[m[0].trainIdx];
      if (back.empty() || back[0].trainIdx != m[0].queryIdx) {
        ++out.rejected_mutual;
        continue;
      }
    }
    kept.push_back(m[0]);
  }
  std::stable_sort(kept.begin(), kept.end(), [](const cv::DMatch& a, const cv::DMatch& b) { return a.distance < b.distance; });
  if (static_cast<int>(kept.size()) > options_.max_matches) {
    out.capped = static_cast<int>(kept.size()) - options_.max_matches;
    kept.resize(options_.max_matches);
  }
  for (const auto& m : kept) {
    out.xa.emplace_back(ka[m.queryIdx].pt.x, ka[m.queryIdx].pt.y);
    out.xb.emplace_back(kb[m.trainIdx].pt.x, kb[m.trainIdx].pt.y);
    out.distance.push_back(m.distance);
    out.index_a.push_back(m.queryIdx);
    out.index_b.push_back(m.trainIdx);
  }
  return out;
}

namespace {
Status CheckDepth(const cv::Mat& d, const CameraIntrinsics& c, const char* name) {
  if (d.empty()) return InvalidArgument(std::string("LiftMatchesTo3D: depth ") + name + " is empty");
  if (d.type() != CV_32F && d.type() != CV_16U)
    return InvalidArgument(std::string("LiftMatchesTo3D: depth ") + name + " must be CV_32F or CV_16U");
  Status s = c.Validate();
  if (!s.ok()) return s.Prepend(std::string("LiftMatchesTo3D: camera ") + name);
  if (d.cols != c.width || d.rows != c.height)
    return InvalidArgument(std::string("LiftMatchesTo3D: depth ") + name + " is " + std::to_string(d.cols) + "x" +
                           std::to_string(d.rows) + " but the camera is " + std::to_string(c.width) + "x" +
                           std::to_string(c.height));
  return Status::Ok();
}
double DepthAt(const cv::Mat& d, const Eigen::Vector2d& x, double scale) {
  const int u = static_cast<int>(std::lround(x.x())), v = static_cast<int>(std::lround(x.y()));
  if (u < 0 || v < 0 || u >= d.cols || v >= d.rows) return std::nan("");
  if (d.type() == CV_32F) return d.at<float>(v, u);
  return d.at<std::uint16_t>(v, u) * scale;
}
}  // namespace

Expected<LiftedMatches> LiftMatchesTo3D(const FeatureMatches& m, const cv::Mat& depth_a, const cv::Mat& depth_b,
                                        const CameraIntrinsics& ca, const CameraIntrinsics& cb, double depth_scale,
                                        double min_depth, double max_depth) {
  NRSLAM_RETURN_IF_ERROR(CheckDepth(depth_a, ca, "A"));
  NRSLAM_RETURN_IF_ERROR(CheckDepth(depth_b, cb, "B"));
  if (!(depth_scale > 0) || !std::isfinite(depth_scale))
    return InvalidArgument("LiftMatchesTo3D: depth_scale = " + std::to_string(depth_scale) + ": must be > 0");
  if (m.xa.size() != m.xb.size()) return InvalidArgument("LiftMatchesTo3D: xa and xb differ in size");
  LiftedMatches out;
  for (std::size_t i = 0; i < m.xa.size(); ++i) {
    const double za = DepthAt(depth_a, m.xa[i], depth_scale), zb = DepthAt(depth_b, m.xb[i], depth_scale);
    const bool ok = std::isfinite(za) && std::isfinite(zb) && za > min_depth && zb > min_depth && za < max_depth &&
                    zb < max_depth && za > 0 && zb > 0;
    if (!ok) {
      ++out.dropped_no_depth;
      continue;
    }
    out.pa.push_back(ca.Unproject(m.xa[i].x(), m.xa[i].y(), za));
    out.pb.push_back(cb.Unproject(m.xb[i].x(), m.xb[i].y(), zb));
    out.match_index.push_back(static_cast<int>(i));
  }
  return out;
}

}  // namespace nrslam
