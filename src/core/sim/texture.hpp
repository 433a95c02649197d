// Internal: procedural albedo textures of the synthetic scenes (CV_32FC3 BGR in [0, 1]).
#pragma once

#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <string>

#include "nrslam/core/status.hpp"

namespace nrslam::sim::detail {

// Smooth noise in [-1, 1] of `rows` x `cols` with features about `feature_px` texels wide.
cv::Mat SmoothNoise(int rows, int cols, double feature_px, std::uint64_t seed);
// Tissue: pink-red base with colour variation, fat patches, a branching vessel network and fine
// detail. texel = metres per texel.
cv::Mat TissueAlbedo(int rows, int cols, double texel, std::uint64_t seed);
// Loads an image file as an albedo of rows x cols; the error names the file.
Expected<cv::Mat> AlbedoFromFile(const std::string& path, int rows, int cols);
// Bilinear lookup at texel coordinates (clamped).
cv::Vec3f SampleBilinear(const cv::Mat& tex, double u, double v);

}  // namespace nrslam::sim::detail
