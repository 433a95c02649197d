// nrslam: sparse colour-feature anchors of pipeline 2 (step 5), matched against a ring of the last
// K keyframes (not every earlier frame: the cost per frame is bounded by K).
//
// A keyframe keeps its image, depth map, intrinsics and a *canonical map*: for each pixel, the
// canonical position of the model sample seen there (z-buffered, NaN where no sample lands; see
// MakeCanonicalMap). Matching the current frame against a keyframe uses nrslam::FeatureMatcher
// (SIFT by default on the CPU, native ORB on the GPU of a CUDA context; ratio test + mutual
// check; a keyframe's features are detected once when it is added, the current frame's once per
// Match call) and LiftMatchesTo3D; a match becomes an anchor
// (canonical position from the keyframe's map, target = the current frame's 3D point, camera
// frame) when both pixels have depth and the keyframe pixel has a canonical position. The
// `max_per_pair` best (smallest descriptor distance) anchors are kept per keyframe pair (seed: 64).
#pragma once

#include <Eigen/Core>
#include <deque>
#include <opencv2/core.hpp>
#include <span>
#include <vector>

#include "nrslam/core/camera.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/features/feature_matcher.hpp"

namespace nrslam {

struct NRSLAM_EXPORT KeyframeAnchorOptions {
  int max_keyframes = 5;          // K, the ring size. >= 1
  int max_per_pair = 64;          // anchors kept per (current, keyframe) pair. >= 1
  FeatureMatcherOptions matcher = [] {
    FeatureMatcherOptions o;
    o.type = FeatureType::kSift;
    o.max_features = 150;         // the seed: <= 150 keypoints per image
    o.max_matches = 128;          // the seed: 128 correspondences between two frames
    return o;
  }();
  double depth_scale = 0.001;     // for CV_16U depth maps, metres per unit
  double min_depth = 0.05, max_depth = 10.0;
  Status Validate() const;
};

struct SparseAnchor {
  Eigen::Vector3f canonical;      // canonical position (from the keyframe's canonical map)
  Eigen::Vector3f target;         // the current frame's point, camera frame, metres
  float distance = 0;             // descriptor distance
  int keyframe = 0;               // id of the keyframe it came from
};

// The canonical map of a view: for each pixel, the canonical point whose warped position (camera
// frame) projects there nearest to the camera. NaN where none. Errors: size mismatch, intrinsics.
NRSLAM_EXPORT Expected<std::vector<Eigen::Vector3f>> MakeCanonicalMap(std::span<const Eigen::Vector3f> canonical,
                                                                      std::span<const Eigen::Vector3f> warped_camera,
                                                                      const CameraIntrinsics& intrinsics);

class NRSLAM_EXPORT KeyframeAnchors {
 public:
  // Features on the CPU (options.matcher.type).
  static Expected<KeyframeAnchors> Create(const KeyframeAnchorOptions& options = {});
  // Features as FeatureMatcher::Create(ctx, options.matcher) picks them: on a CUDA context
  // options.matcher.cuda_type (native ORB on the GPU by default) unless it is empty.
  static Expected<KeyframeAnchors> Create(const Context& ctx, const KeyframeAnchorOptions& options);

  // Features of an image (8-bit gray or BGR, the intrinsics' size) with the ring's matcher, for the
  // FeatureSet overloads below: a caller that matches a frame and then adds it as a keyframe
  // detects it once. Errors: empty/mistyped image, size not matching the intrinsics.
  Expected<FeatureSet> Detect(const cv::Mat& image, const CameraIntrinsics& intrinsics) const;

  // Adds a keyframe (the oldest leaves the ring when K are held). Returns its id (0, 1, ...).
  // Errors: empty/mistyped image or depth, sizes not matching the intrinsics or the canonical map.
  Expected<int> AddKeyframe(const cv::Mat& image, const cv::Mat& depth, const CameraIntrinsics& intrinsics,
                            std::vector<Eigen::Vector3f> canonical_map);
  // The same with the image's features from Detect().
  Expected<int> AddKeyframe(FeatureSet features, const cv::Mat& depth, const CameraIntrinsics& intrinsics,
                            std::vector<Eigen::Vector3f> canonical_map);

  // Anchors of the current frame against every keyframe in the ring.
  Expected<std::vector<SparseAnchor>> Match(const cv::Mat& image, const cv::Mat& depth,
                                            const CameraIntrinsics& intrinsics) const;
  // The same with the current frame's features from Detect().
  Expected<std::vector<SparseAnchor>> Match(const FeatureSet& current, const cv::Mat& depth,
                                            const CameraIntrinsics& intrinsics) const;

  int num_keyframes() const { return static_cast<int>(ring_.size()); }
  std::vector<int> keyframe_ids() const;
  const KeyframeAnchorOptions& options() const { return options_; }

 private:
  struct Keyframe {
    int id = 0;
    cv::Mat depth;
    FeatureSet features;  // detected once, when the keyframe is added
    CameraIntrinsics intrinsics;
    std::vector<Eigen::Vector3f> canonical_map;
  };
  KeyframeAnchorOptions options_;
  FeatureMatcher matcher_;
  std::deque<Keyframe> ring_;
  int next_id_ = 0;
  explicit KeyframeAnchors(const KeyframeAnchorOptions& o, FeatureMatcher m) : options_(o), matcher_(std::move(m)) {}
};

}  // namespace nrslam
