// nrslam: dense disparity and depth from a rectified stereo pair (semi-global matching).
//
// Method (identical on the CPU and CUDA backends):
//   1. 9x7 census transform of both grey images (62 bits: neighbour darker than the centre);
//   2. matching cost = Hamming distance of the census strings (0..62) for every disparity
//      d in [min_disparity, max_disparity); a right pixel outside the image costs 62;
//   3. SGM aggregation over 4 or 8 paths with penalties P1 (|dd| = 1) and P2 (|dd| > 1), P2
//      lowered across intensity edges: P2' = max(P1, P2 * g / (g + |I(p) - I(p - r)|)), g =
//      p2_edge_gamma (0 = constant P2);
//   4. winner-take-all with a uniqueness test, sub-pixel refinement, a left-right consistency
//      check against the right disparity taken from the same aggregated volume;
//   5. pixels that are saturated (specular highlights) or texture-poor are marked invalid;
//   6. a speckle filter invalidates small connected disparity islands.
// Invalid pixels are never filled: their disparity is NaN, validity 0, confidence 0, depth 0.
//
// Disparity convention: x_right = x_left - d (left view), in pixels of the input images.
#pragma once

#include <memory>
#include <string>
#include <string_view>

#include <opencv2/core/mat.hpp>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/image.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

enum class SubpixelMethod { kNone, kParabola, kEquiangular };
NRSLAM_EXPORT std::string_view ToString(SubpixelMethod m);  // "none", "parabola", "equiangular"
NRSLAM_EXPORT Expected<SubpixelMethod> ParseSubpixelMethod(std::string_view text);

struct StereoOptions {
  // Disparity search range [min_disparity, max_disparity), pixels. Any integers with
  // max > min, max - min <= 1024, |min| < image width and max <= image width.
  int min_disparity = 0;
  int max_disparity = 128;
  // SGM aggregation paths: 4 (horizontal + vertical) or 8 (plus diagonals). 4 is the default:
  // on the shared pairs 8 paths change bad-2 by at most 1 percentage point at 1.3-5x the CPU time.
  int num_paths = 4;
  // Penalty for a disparity change of 1 px between neighbours, census-Hamming units (cost 0..62).
  // 0 <= p1 < p2.
  int p1 = 10;
  // Penalty for a disparity jump of more than 1 px, same units. p1 < p2 <= 2000.
  int p2 = 120;
  // Intensity-edge adaptation of P2, grey levels; 0 = constant P2. Must be >= 0.
  int p2_edge_gamma = 24;
  // Uniqueness, percent: a pixel is valid only if every disparity more than 1 px away from the
  // best costs at least best * 100 / (100 - uniqueness_ratio). 0 = off; 0 <= value < 100.
  int uniqueness_ratio = 5;
  SubpixelMethod subpixel = SubpixelMethod::kEquiangular;
  // Left-right consistency: invalid where |d_left(x) - d_right(x - d_left)| > lr_max_diff px.
  bool left_right_check = true;
  int lr_max_diff = 1;  // px, >= 0
  // Speckle filter: connected regions (4-neighbours whose disparities differ by <= speckle_range
  // px) smaller than speckle_window pixels are invalidated. speckle_window = 0 turns it off.
  int speckle_window = 100;     // pixels, >= 0
  float speckle_range = 2.0f;   // px, > 0
  // Left pixels with grey value >= saturation_level are invalid (specular highlights);
  // 256 = off. 1 <= value <= 256.
  int saturation_level = 250;
  // Texture gate: mean absolute horizontal grey difference inside the 9x7 census window below
  // this is texture-poor and invalid; grey levels, 0 = off, >= 0 and finite.
  float min_texture = 0.25f;

  // Names the first bad field, e.g. "StereoOptions.num_paths = 6: must be 4 or 8".
  NRSLAM_EXPORT Status Validate() const;

  // The defaults above: 4 paths, equiangular sub-pixel, left-right check, speckle filter.
  static StereoOptions Default() { return {}; }
  // 4 paths, no speckle filter: the fastest configuration.
  static StereoOptions Fast() {
    StereoOptions o;
    o.num_paths = 4;
    o.speckle_window = 0;
    return o;
  }
  // 8 paths, larger speckle window and stricter uniqueness: fewer, more reliable pixels.
  static StereoOptions Accurate() {
    StereoOptions o;
    o.num_paths = 8;
    o.uniqueness_ratio = 10;
    o.speckle_window = 200;
    return o;
  }
};

struct StereoResult {
  cv::Mat disparity;   // CV_32FC1, px; NaN where invalid
  cv::Mat valid;       // CV_8UC1, 255 = valid, 0 = invalid
  cv::Mat confidence;  // CV_32FC1 in [0, 1]: (c2 - c1) / c2 of the best and best non-adjacent
                       // aggregated costs; 0 where invalid
  BackendKind backend = BackendKind::kCpu;  // what actually ran
  double valid_fraction = 0;                // share of valid pixels, 0..1
};

class NRSLAM_EXPORT StereoMatcher {
 public:
  // Validates the options; the matcher keeps its work buffers between calls (in the memory of
  // ctx's backend), so re-use one matcher for a sequence of equally sized frames.
  static Expected<StereoMatcher> Create(const Context& ctx, const StereoOptions& options = {});

  StereoMatcher(StereoMatcher&&) noexcept;
  StereoMatcher& operator=(StereoMatcher&&) noexcept;
  ~StereoMatcher();

  // left/right: rectified images of the same size and format, kGray8 or kBgr8 (colour is
  // converted to grey). Errors: empty images, different sizes or formats, other formats, a
  // disparity range that does not fit the image width.
  Expected<StereoResult> Compute(const ImageView& left, const ImageView& right);
  Expected<StereoResult> Compute(const cv::Mat& left, const cv::Mat& right) {
    return Compute(ImageView(left), ImageView(right));
  }

  const StereoOptions& options() const;
  const Context& context() const;

 private:
  struct Impl;
  explicit StereoMatcher(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// Depth in metres (CV_32FC1) along the optical axis: z = fx * baseline / d; 0 where invalid or
// d <= 0. Errors: a bad rig, or a rig whose image size differs from the disparity's.
NRSLAM_EXPORT Expected<cv::Mat> DisparityToDepth(const StereoResult& result, const StereoRig& rig);
// The same with the rows in parallel on ctx's host threads.
NRSLAM_EXPORT Expected<cv::Mat> DisparityToDepth(const Context& ctx, const StereoResult& result, const StereoRig& rig);

// One point per valid pixel with d > 0, in the left camera frame (metres), coloured from
// `left_image` (kBgr8 or kGray8, same size); scalars "confidence" and "disparity_px".
NRSLAM_EXPORT Expected<PointCloud> DisparityToPointCloud(const StereoResult& result, const StereoRig& rig,
                                                        const ImageView& left_image);

}  // namespace nrslam
