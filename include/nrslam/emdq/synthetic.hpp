// nrslam: synthetic match sets for EMDQ (design/EMDQ.md section 5): inliers under a smooth non-rigid
// warp with Gaussian noise, plus uniformly drawn outliers, with ground-truth labels.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <vector>

#include "nrslam/export.hpp"

namespace nrslam {

struct SyntheticMatchOptions {
  int num_matches = 1000;        // N, inliers + outliers. >= 1
  double outlier_ratio = 0.5;    // in [0, 1]
  // 2D: frame size, pixels; 3D: a sheet of width x height metres (z = bumps around depth).
  double width = 800, height = 600;
  double depth = 0.5;            // 3D only: mean z of the sheet, metres
  double noise = 1.0;            // inlier noise, std per axis (px or m)
  // Non-rigid part: amplitude (px or m) and wavelength (px or m) of the sinusoidal displacement.
  double warp_amplitude = 20.0;
  double warp_wavelength = 400.0;
  double rotation_deg = 5.0;     // global rotation (about z in 2D, about a tilted axis in 3D)
  double scale = 1.05;           // global scale
  // An outlier is redrawn while its error |x1 - f(x2)| is below this (px or m), so every outlier is
  // really wrong.
  double min_outlier_error = 40.0;
  std::uint64_t seed = 1;
};

struct SyntheticMatches {
  std::vector<Eigen::Vector3d> x1, x2;  // 2D: z = 0. x1 ~= f(x2)
  std::vector<std::uint8_t> inlier;     // ground truth
};

// The true warp f (X2 -> X1) of a synthetic set, exposed for field checks.
NRSLAM_EXPORT Eigen::Vector3d SyntheticWarp(const SyntheticMatchOptions& o, int dims, const Eigen::Vector3d& x2);

NRSLAM_EXPORT SyntheticMatches MakeSyntheticMatches(const SyntheticMatchOptions& o, int dims);

// Default 3D options: a 0.2 x 0.15 m sheet at 0.5 m, 0.5 mm noise, 5 mm bumps over 0.1 m.
NRSLAM_EXPORT SyntheticMatchOptions SyntheticMatchOptions3D();

}  // namespace nrslam
