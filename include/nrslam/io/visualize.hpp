// nrslam: false-colour PNG visualisations of depth, disparity and error maps, with a colour bar,
// value labels and a distinct colour for invalid pixels.
#pragma once

#include <opencv2/core/mat.hpp>
#include <string>
#include <string_view>
#include <utility>

#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"

namespace nrslam::io {

enum class Colormap { kTurbo, kViridis, kInferno, kJet, kGray };

struct ColorBarOptions {
  Colormap colormap = Colormap::kTurbo;
  // Pixels that are not finite are always invalid; with this set, exact zeros too (depth and
  // disparity use 0 = none; leave it off for error maps, where 0 is a value).
  bool zero_is_invalid = false;
  Rgb8 invalid_color{255, 255, 255};  // white: not part of any of the colour maps above except kGray
  int bar_width_px = 20;              // width of the colour bar, pixels, >= 4
  int num_labels = 5;                 // value labels along the bar (vmin ... vmax), >= 2
  bool show_invalid_fraction = true;  // an "invalid NN.N%" swatch under the bar

  NRSLAM_EXPORT Status Validate() const;
};

// Maps `values` (one channel: CV_32F, CV_64F, CV_16U or CV_8U) linearly from [vmin, vmax]
// (clamped) to the colour map, and returns a CV_8UC3 BGR image: the map, a title strip with
// `label` (e.g. "depth [mm]") and a labelled colour bar on the right. vmin < vmax, both finite.
NRSLAM_EXPORT Expected<cv::Mat> ColorizeWithBar(const cv::Mat& values, float vmin, float vmax, std::string_view label,
                                                const ColorBarOptions& options = {});

// The [lo, hi] percentiles (0..100) of the valid pixels (finite, and non-zero when
// zero_is_invalid): a robust display range. Error when no pixel is valid.
NRSLAM_EXPORT Expected<std::pair<float, float>> ValueRange(const cv::Mat& values, bool zero_is_invalid = false,
                                                           double lo_percent = 1.0, double hi_percent = 99.0);

// Writes an 8-bit (1, 3 or 4 channel) or 16-bit image as PNG; the error names the file.
NRSLAM_EXPORT Status WritePng(const std::string& path, const cv::Mat& image);

}  // namespace nrslam::io
