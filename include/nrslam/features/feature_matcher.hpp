// nrslam: feature detection, description and matching on OpenCV (ORB by default, SIFT and AKAZE as
// options), with the ratio test, a mutual (cross) check and caps on features and matches; and
// lifting of 2D matches to 3D with depth maps and intrinsics.
#pragma once

#include <Eigen/Core>
#include <opencv2/core.hpp>
#include <opencv2/core/types.hpp>
#include <optional>
#include <string_view>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/features/native_orb.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

// kNativeOrb: our own FAST + rotated BRIEF (nrslam/features/native_orb.hpp), which runs on the
// matcher's context backend (CPU or CUDA); the others are OpenCV's, always on the CPU.
enum class FeatureType { kOrb, kSift, kAkaze, kNativeOrb };
NRSLAM_EXPORT std::string_view ToString(FeatureType t);  // "orb", "sift", "akaze", "native-orb"
NRSLAM_EXPORT Expected<FeatureType> ParseFeatureType(std::string_view text);

struct NRSLAM_EXPORT FeatureMatcherOptions {
  // The detector on a CPU context (and on a CUDA context when cuda_type is empty).
  FeatureType type = FeatureType::kOrb;
  // The detector on a CUDA context. kNativeOrb by default: detection, description and matching
  // stay on the GPU instead of returning each frame to the host for OpenCV's detectors. Empty =
  // `type` on every backend (e.g. to compare the backends on the same host features).
  std::optional<FeatureType> cuda_type = FeatureType::kNativeOrb;
  int max_features = 1500;      // per image (strongest kept). >= 1
  int max_matches = 500;        // best (smallest descriptor distance) kept. >= 1
  // Lowe ratio test: best / second-best distance must be below this. In (0, 1]; 1 = off.
  double ratio = 0.8;
  bool mutual_check = true;     // keep a -> b only when b's best match is a
  // Spread: the image is split into grid_cols x grid_rows cells and each keeps its strongest
  // max_features / cells keypoints (detection asks for 4x max_features with a lower FAST threshold
  // for ORB), so weakly textured parts of the image get features too. 0 x 0 = off (strongest
  // keypoints of the whole image). Both 0 or both >= 1.
  int grid_cols = 0;
  int grid_rows = 0;
  // kNativeOrb only: FAST threshold, pyramid levels and scale. Its max_features, grid_cols and
  // grid_rows are ignored (the fields above are used).
  NativeOrbOptions native;
  Status Validate() const;
};

struct FeatureMatches {
  std::vector<Eigen::Vector2d> xa, xb;  // pixel coordinates of each match in image A and image B
  std::vector<float> distance;          // descriptor distance
  std::vector<int> index_a, index_b;    // keypoint indices
  int num_features_a = 0, num_features_b = 0;
  int rejected_ratio = 0;               // matches removed by the ratio test
  int rejected_mutual = 0;              // by the mutual check
  int capped = 0;                       // by max_matches
  BackendKind backend = BackendKind::kCpu;  // what ran the descriptor matching
};

// Keypoints and descriptors of one image (Detect), reusable across Match calls.
struct FeatureSet {
  std::vector<cv::KeyPoint> keypoints;
  cv::Mat descriptors;
  BackendKind backend = BackendKind::kCpu;  // what ran the detection
  // kNativeOrb: the native result (descriptors also on the device for the CUDA backend).
  std::shared_ptr<const NativeOrbFeatures> native;
};

// The detector that `o` selects on `ctx`: o.cuda_type on a CUDA context when set, else o.type.
NRSLAM_EXPORT FeatureType ResolveFeatureType(const FeatureMatcherOptions& o, const Context& ctx);

// Threads: OpenCV's detectors and the host matching keep no state between calls, so one matcher
// (or its copies) may serve several threads. A kNativeOrb matcher's copies share one NativeOrb,
// whose calls must not overlap: give each thread its own Create()d matcher.
class NRSLAM_EXPORT FeatureMatcher {
 public:
  // A matcher on the CPU (options.type); kNativeOrb then runs on a CPU context with the default
  // thread count.
  static Expected<FeatureMatcher> Create(const FeatureMatcherOptions& options = {});
  // The detector ResolveFeatureType(options, ctx); kNativeOrb runs on ctx's backend (CUDA when
  // ctx is CUDA), OpenCV's types on the host.
  static Expected<FeatureMatcher> Create(const Context& ctx, const FeatureMatcherOptions& options = {});

  // Detects, describes and matches two images (8-bit gray or BGR). Errors: empty image, wrong type
  // (which image is named). No features is not an error: the result is empty.
  Expected<FeatureMatches> Match(const cv::Mat& image_a, const cv::Mat& image_b) const;
  // The two halves of Match: detection and description of one image (errors as Match), and
  // matching of two feature sets (a sequence detects each frame once and matches it twice).
  Expected<FeatureSet> Detect(const cv::Mat& image) const;
  Expected<FeatureMatches> Match(const FeatureSet& a, const FeatureSet& b) const;

  // The options as created; options().type is the detector that runs (resolved for the
  // context, see ResolveFeatureType).
  const FeatureMatcherOptions& options() const { return options_; }

 private:
  FeatureMatcherOptions options_;
  std::shared_ptr<const NativeOrb> native_;  // kNativeOrb only
  // Runs the host matching of 256-bit binary descriptors (ORB's, and native ORB sets without
  // device data); empty: Context::Cpu().
  Context host_;
};

struct LiftedMatches {
  std::vector<Eigen::Vector3d> pa, pb;  // camera-frame points, metres
  std::vector<int> match_index;         // index into the FeatureMatches kept
  int dropped_no_depth = 0;             // matches with an invalid depth in A or B (0, NaN, inf, out of range)
};

// Lifts matches to 3D with depth maps (CV_32F metres, or CV_16U scaled by depth_scale metres per
// unit) read at the nearest pixel. Depths outside (min_depth, max_depth) are invalid. Errors: empty
// or wrongly typed depth, depth size not matching the intrinsics, invalid intrinsics.
NRSLAM_EXPORT Expected<LiftedMatches> LiftMatchesTo3D(const FeatureMatches& matches, const cv::Mat& depth_a,
                                                      const cv::Mat& depth_b, const CameraIntrinsics& camera_a,
                                                      const CameraIntrinsics& camera_b, double depth_scale = 0.001,
                                                      double min_depth = 0.0, double max_depth = 1e9);

}  // namespace nrslam
