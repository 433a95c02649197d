#include "nrslam/volumetric/keyframe_anchors.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

#include "validate.hpp"

namespace nrslam {

Status KeyframeAnchorOptions::Validate() const {
  constexpr const char* kOwner = "KeyframeAnchorOptions";
  NRSLAM_OPTION_GE(kOwner, max_keyframes, 1);
  NRSLAM_OPTION_GE(kOwner, max_per_pair, 1);
  NRSLAM_OPTION_GT(kOwner, depth_scale, 0);
  NRSLAM_OPTION_GE(kOwner, min_depth, 0);
  NRSLAM_CHECK_OPTION(kOwner, max_depth, max_depth > min_depth, "> min_depth");
  Status s = matcher.Validate();
  if (!s.ok()) return s.Prepend("KeyframeAnchorOptions.matcher");
  return Status::Ok();
}

Expected<std::vector<Eigen::Vector3f>> MakeCanonicalMap(std::span<const Eigen::Vector3f> canonical,
                                                        std::span<const Eigen::Vector3f> warped_camera,
                                                        const CameraIntrinsics& intrinsics) {
  NRSLAM_RETURN_IF_ERROR(intrinsics.Validate());
  if (canonical.size() != warped_camera.size())
    return InvalidArgument("MakeCanonicalMap: " + std::to_string(canonical.size()) + " canonical points for " +
                           std::to_string(warped_camera.size()) + " warped points");
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const std::size_t npix = static_cast<std::size_t>(intrinsics.width) * intrinsics.height;
  std::vector<Eigen::Vector3f> map(npix, Eigen::Vector3f(nan, nan, nan));
  std::vector<float> zbuf(npix, std::numeric_limits<float>::infinity());
  for (std::size_t i = 0; i < canonical.size(); ++i) {
    const Eigen::Vector3f& p = warped_camera[i];
    if (!p.allFinite() || !canonical[i].allFinite() || !(p.z() > 0)) continue;
    const Eigen::Vector2d uv = intrinsics.Project(p.cast<double>());
    if (!intrinsics.Contains(uv.x(), uv.y())) continue;
    const int u = std::min(intrinsics.width - 1, static_cast<int>(std::floor(uv.x() + 0.5)));
    const int v = std::min(intrinsics.height - 1, static_cast<int>(std::floor(uv.y() + 0.5)));
    const std::size_t k = static_cast<std::size_t>(v) * intrinsics.width + u;
    if (p.z() < zbuf[k]) {
      zbuf[k] = p.z();
      map[k] = canonical[i];
    }
  }
  return map;
}

Expected<KeyframeAnchors> KeyframeAnchors::Create(const KeyframeAnchorOptions& options) {
  return Create(Context::Cpu(), options);
}

Expected<KeyframeAnchors> KeyframeAnchors::Create(const Context& ctx, const KeyframeAnchorOptions& options) {
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  if (!ctx.valid()) return InvalidArgument("KeyframeAnchors::Create: the Context is empty (use Context::Create)");
  auto m = FeatureMatcher::Create(ctx, options.matcher);
  if (!m.ok()) return m.status();
  return KeyframeAnchors(options, std::move(m).value());
}

namespace {
Status CheckImage(const cv::Mat& image, const CameraIntrinsics& K, const char* where) {
  NRSLAM_RETURN_IF_ERROR(K.Validate());
  if (image.empty()) return InvalidArgument(std::string(where) + ": the image is empty");
  if (image.type() != CV_8UC1 && image.type() != CV_8UC3)
    return InvalidArgument(std::string(where) + ": the image must be 8-bit gray or BGR");
  if (image.cols != K.width || image.rows != K.height)
    return InvalidArgument(std::string(where) + ": image " + std::to_string(image.cols) + "x" + std::to_string(image.rows) +
                           " does not match the intrinsics " + std::to_string(K.width) + "x" + std::to_string(K.height));
  return Status::Ok();
}
Status CheckDepth(const cv::Mat& depth, const CameraIntrinsics& K, const char* where) {
  NRSLAM_RETURN_IF_ERROR(K.Validate());
  if (depth.empty()) return InvalidArgument(std::string(where) + ": the depth map is empty");
  if (depth.type() != CV_32FC1 && depth.type() != CV_16UC1)
    return InvalidArgument(std::string(where) + ": the depth map must be CV_32F (metres) or CV_16U");
  if (depth.cols != K.width || depth.rows != K.height)
    return InvalidArgument(std::string(where) + ": depth " + std::to_string(depth.cols) + "x" + std::to_string(depth.rows) +
                           " does not match the intrinsics " + std::to_string(K.width) + "x" + std::to_string(K.height));
  return Status::Ok();
}
}  // namespace

Expected<FeatureSet> KeyframeAnchors::Detect(const cv::Mat& image, const CameraIntrinsics& intrinsics) const {
  NRSLAM_RETURN_IF_ERROR(CheckImage(image, intrinsics, "KeyframeAnchors::Detect"));
  return matcher_.Detect(image);
}

Expected<int> KeyframeAnchors::AddKeyframe(const cv::Mat& image, const cv::Mat& depth, const CameraIntrinsics& intrinsics,
                                           std::vector<Eigen::Vector3f> canonical_map) {
  NRSLAM_RETURN_IF_ERROR(CheckImage(image, intrinsics, "KeyframeAnchors::AddKeyframe"));
  NRSLAM_RETURN_IF_ERROR(CheckDepth(depth, intrinsics, "KeyframeAnchors::AddKeyframe"));
  auto features = matcher_.Detect(image);
  if (!features.ok()) return features.status();
  return AddKeyframe(std::move(features).value(), depth, intrinsics, std::move(canonical_map));
}

Expected<int> KeyframeAnchors::AddKeyframe(FeatureSet features, const cv::Mat& depth, const CameraIntrinsics& intrinsics,
                                           std::vector<Eigen::Vector3f> canonical_map) {
  NRSLAM_RETURN_IF_ERROR(CheckDepth(depth, intrinsics, "KeyframeAnchors::AddKeyframe"));
  if (canonical_map.size() != static_cast<std::size_t>(intrinsics.width) * intrinsics.height)
    return InvalidArgument("KeyframeAnchors::AddKeyframe: the canonical map has " + std::to_string(canonical_map.size()) +
                           " entries, the image " + std::to_string(intrinsics.width * intrinsics.height));
  Keyframe k;
  k.id = next_id_++;
  k.features = std::move(features);
  k.depth = depth.clone();
  k.intrinsics = intrinsics;
  k.canonical_map = std::move(canonical_map);
  ring_.push_back(std::move(k));
  while (static_cast<int>(ring_.size()) > options_.max_keyframes) ring_.pop_front();
  return ring_.back().id;
}

std::vector<int> KeyframeAnchors::keyframe_ids() const {
  std::vector<int> ids;
  for (const auto& k : ring_) ids.push_back(k.id);
  return ids;
}

Expected<std::vector<SparseAnchor>> KeyframeAnchors::Match(const cv::Mat& image, const cv::Mat& depth,
                                                           const CameraIntrinsics& intrinsics) const {
  NRSLAM_RETURN_IF_ERROR(CheckImage(image, intrinsics, "KeyframeAnchors::Match"));
  NRSLAM_RETURN_IF_ERROR(CheckDepth(depth, intrinsics, "KeyframeAnchors::Match"));
  if (ring_.empty()) return std::vector<SparseAnchor>{};
  auto current = matcher_.Detect(image);
  if (!current.ok()) return current.status();
  return Match(*current, depth, intrinsics);
}

Expected<std::vector<SparseAnchor>> KeyframeAnchors::Match(const FeatureSet& current, const cv::Mat& depth,
                                                           const CameraIntrinsics& intrinsics) const {
  NRSLAM_RETURN_IF_ERROR(CheckDepth(depth, intrinsics, "KeyframeAnchors::Match"));
  std::vector<SparseAnchor> out;
  for (const Keyframe& kf : ring_) {
    auto m = matcher_.Match(kf.features, current);
    if (!m.ok()) return m.status();
    auto lifted = LiftMatchesTo3D(*m, kf.depth, depth, kf.intrinsics, intrinsics, options_.depth_scale,
                                  options_.min_depth, options_.max_depth);
    if (!lifted.ok()) return lifted.status();
    std::vector<SparseAnchor> pair;
    for (std::size_t j = 0; j < lifted->pb.size(); ++j) {
      const int mi = lifted->match_index[j];
      const Eigen::Vector2d xa = m->xa[static_cast<std::size_t>(mi)];
      const int u = std::clamp(static_cast<int>(std::floor(xa.x() + 0.5)), 0, kf.intrinsics.width - 1);
      const int v = std::clamp(static_cast<int>(std::floor(xa.y() + 0.5)), 0, kf.intrinsics.height - 1);
      const Eigen::Vector3f& c = kf.canonical_map[static_cast<std::size_t>(v) * kf.intrinsics.width + u];
      if (!c.allFinite()) continue;
      SparseAnchor a;
      a.canonical = c;
      a.target = lifted->pb[j].cast<float>();
      a.distance = m->distance[static_cast<std::size_t>(mi)];
      a.keyframe = kf.id;
      pair.push_back(a);
    }
    std::stable_sort(pair.begin(), pair.end(), [](const SparseAnchor& x, const SparseAnchor& y) { return x.distance < y.distance; });
    if (static_cast<int>(pair.size()) > options_.max_per_pair) pair.resize(static_cast<std::size_t>(options_.max_per_pair));
    out.insert(out.end(), pair.begin(), pair.end());
  }
  return out;
}

}  // namespace nrslam
