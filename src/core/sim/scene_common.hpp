// Internal: shading and sensor model shared by the synthetic scenes.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <functional>
#include <vector>
#include <opencv2/core/mat.hpp>
#include <opencv2/core/matx.hpp>

#include "nrslam/core/backend.hpp"
#include "nrslam/sim/common.hpp"
#include "sim/heightfield.hpp"

namespace nrslam::sim::detail {

struct ShadingParams {
  double noise_sigma = 2.5;        // grey levels
  double specular = 0.9;           // specular strength (1 = white at full light)
  double shininess = 40;           // Blinn-Phong exponent
  double vignetting = 0.35;        // fractional fall-off at the corners
  double ambient = 0.06;           // fraction of light that is not direct
  double reference_distance = 0.055;  // metres at which the light gives full brightness
  double background = 8;           // grey level where no surface is seen
  std::uint64_t seed = 1, frame = 0, view = 0;
  // Albedo lookup: texel size and the scene-plane coordinates of texel (0, 0), metres.
  double texel = 0.00005, tex_x0 = 0, tex_y0 = 0;
};

// Noise-free image (CV_32FC3 BGR grey levels, unclamped): point light at `light` (scene frame),
// viewer at `eye`, Blinn-Phong with light fall-off 1/r^2 and vignetting. Fills the specular part of
// `stats` (highlight_fraction, valid_fraction) when given.
// Per-pixel material override: albedo (BGR in [0, 1]), specular strength and exponent of pixel k.
using MaterialFn = std::function<void(int k, cv::Vec3f* albedo, double* specular, double* shininess)>;
cv::Mat ShadeLinear(const Context& ctx, const Hits& hits, const Eigen::Vector3d& eye, const Eigen::Vector3d& light,
                    const cv::Mat& albedo, const ShadingParams& p, RenderStats* stats,
                    const MaterialFn* material = nullptr, std::vector<float>* specular_levels = nullptr);
// Adds Gaussian sensor noise (seeded by seed, frame, view, pixel), rounds and clamps to CV_8UC3;
// fills stats->mean_grey when given.
cv::Mat Finish(const Context& ctx, const cv::Mat& linear, const ShadingParams& p, RenderStats* stats);

}  // namespace nrslam::sim::detail
