// nrslam: the native ORB-class front end, one algorithm on both backends (CPU with TBB, CUDA):
// FAST-9 corners with 3x3 non-maximum suppression on an image pyramid, ranking by the Harris
// response with optional grid bucketing and a cap, intensity-centroid orientation, and 256-bit
// rotated BRIEF descriptors on a deterministic Gaussian sampling pattern of our own (seeded
// generator, not OpenCV's learned table), plus brute-force Hamming matching with Lowe's ratio test,
// a mutual check and a cap. On the CUDA backend detection, description and matching run on the
// device; descriptors stay on the device between Detect and Match, and only the results (keypoints,
// descriptors, per-query best matches) come back. See docs/features.md.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <opencv2/core.hpp>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

struct NRSLAM_EXPORT NativeOrbOptions {
  int max_features = 1500;     // per image (strongest kept). >= 1
  int fast_threshold = 20;     // FAST-9 intensity threshold, in [1, 254]
  int num_levels = 4;          // pyramid levels, in [1, 8]; levels smaller than 48 px are skipped
  double scale_factor = 1.3;   // between levels, in (1, 2]
  // Features per level follow a geometric series (ratio 1 / scale_factor) that sums to max_features.
  // Grid bucketing per level: each level is split into grid_cols x grid_rows cells that keep
  // max(1, level budget / cells) keypoints each. 0 x 0 = off. Both 0 or both in [1, 64].
  int grid_cols = 0;
  int grid_rows = 0;
  Status Validate() const;
};

struct NativeOrbMatchOptions {
  int max_matches = 500;     // smallest distances kept (ties: lower index in A first). >= 1
  double ratio = 0.8;        // best < ratio * second best; in (0, 1]; 1 = off
  bool mutual_check = true;  // keep a -> b only when b's best match is a
};

struct NativeOrbKeypoint {
  float x = 0, y = 0;      // level-0 pixels (pixel centres at integers)
  float angle_deg = 0;     // [0, 360), image axes (x right, y down)
  float response = 0;      // Harris response (25 det - trace^2 of the 7x7 Sobel structure tensor)
  int level = 0;           // pyramid level
  float size = 31;         // patch diameter in level-0 pixels
};

using NativeOrbDescriptor = std::array<std::uint32_t, 8>;  // bit k = word k / 32, bit k % 32

// Keypoints and descriptors of one image, in rank order (level, cell, response). `device` holds
// the descriptors in the detecting backend's memory (CUDA) for Match; opaque.
struct NativeOrbFeatures {
  std::vector<NativeOrbKeypoint> keypoints;
  std::vector<NativeOrbDescriptor> descriptors;
  int image_width = 0, image_height = 0;
  BackendKind backend = BackendKind::kCpu;  // what ran the detection
  std::shared_ptr<const void> device;
};

struct NativeOrbMatches {
  std::vector<int> index_a, index_b;  // keypoint indices, ascending distance
  std::vector<int> distance;          // Hamming distance
  int rejected_ratio = 0, rejected_mutual = 0, capped = 0;
  BackendKind backend = BackendKind::kCpu;  // what ran the matching
};

class NRSLAM_EXPORT NativeOrb {
 public:
  // Validates the options. The object keeps work buffers in ctx's memory between calls: re-use one
  // for a sequence; calls on one object must not overlap (not thread-safe).
  static Expected<NativeOrb> Create(const Context& ctx, const NativeOrbOptions& options = {});

  // 8-bit gray or BGR image. Errors: empty image, wrong type, CUDA failures. An image too small
  // for any level (< 48 px a side) or without corners gives an empty result, not an error.
  Expected<NativeOrbFeatures> Detect(const cv::Mat& image) const;
  // Errors: bad match options, feature sets whose descriptor and keypoint counts differ. Sets from
  // the CPU backend are matched on the CPU; two sets detected by this CUDA object on the device.
  Expected<NativeOrbMatches> Match(const NativeOrbFeatures& a, const NativeOrbFeatures& b,
                                   const NativeOrbMatchOptions& options = {}) const;

  const NativeOrbOptions& options() const { return options_; }
  const Context& context() const { return ctx_; }

  // The 256 tests of the unrotated sampling pattern as (x1, y1, x2, y2) offsets in pixels.
  static std::vector<std::array<int, 4>> SamplingPattern();

  struct State;

 private:
  Context ctx_;
  NativeOrbOptions options_;
  std::shared_ptr<State> state_;
};

}  // namespace nrslam
