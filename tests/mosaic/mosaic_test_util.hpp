// Helpers of the template-map tests (host and CUDA): tissue-scene frames with ground truth, surface
// consistency against the analytic surface, and the sharpness experiment (MBB vs linear).
#pragma once

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <random>
#include <vector>

#include "nrslam/mosaic/template_map.hpp"
#include "nrslam/sim/tissue_scene.hpp"

namespace nrslam::test::mosaic {

inline sim::TissueSceneOptions SmallScene(bool breathing) {
  sim::TissueSceneOptions o;
  o.width = 320;
  o.height = 240;
  o.focal_px = 250;
  o.breathing = breathing;
  return o;
}

struct GtFrame {
  cv::Mat color, depth;
  SE3 T_wc;
  double t = 0;
};

inline std::vector<GtFrame> RenderFrames(sim::TissueScene& scene, const std::vector<int>& indices) {
  std::vector<GtFrame> out;
  for (int i : indices) {
    auto f = scene.Render(i);
    if (!f.ok()) throw Error(f.status());
    out.push_back({f->left, f->gt_depth, *f->gt_T_world_camera, f->timestamp});
  }
  return out;
}

// Surface consistency of the template in a ground-truth frame: each canonical point is moved with
// the scene's exact deformation to time t and projected; where it lands on a pixel with GT depth,
// |z - gt| is its error. Points farther than `occluded_m` behind the GT surface count as hidden.
struct Consistency {
  std::size_t landed = 0;      // points that landed on a GT pixel and are not hidden
  double median_err = 0, p99_err = 0;
  double frac_off = 0;         // of landed points, |err| > off_band
  double points_per_pixel = 0; // landed points / pixels hit
};
inline Consistency CheckSurface(const PointCloud& pc, const sim::TissueScene& scene, const GtFrame& f,
                                const CameraIntrinsics& K, double off_band, double occluded_m = 0.004) {
  const SE3 T_cw = f.T_wc.inverse();
  std::vector<double> errs;
  cv::Mat hits(f.depth.size(), CV_32S, cv::Scalar(0));
  std::size_t off = 0;
  for (const auto& p : pc.positions) {
    const Eigen::Vector3d y = scene.DeformedPosition(p.cast<double>(), f.t);
    const Eigen::Vector3d c = T_cw * y;
    if (c.z() <= 0) continue;
    const Eigen::Vector2d uv = K.Project(c);
    const int u = static_cast<int>(std::lround(uv.x())), v = static_cast<int>(std::lround(uv.y()));
    if (u < 1 || v < 1 || u + 1 >= K.width || v + 1 >= K.height) continue;
    const float g = f.depth.at<float>(v, u);
    if (!(g > 0)) continue;
    // Bilinear GT depth at the projection (the GT surface is smooth).
    const int u0 = static_cast<int>(std::floor(uv.x())), v0 = static_cast<int>(std::floor(uv.y()));
    const float a = static_cast<float>(uv.x() - u0), b = static_cast<float>(uv.y() - v0);
    const float d00 = f.depth.at<float>(v0, u0), d01 = f.depth.at<float>(v0, u0 + 1),
                d10 = f.depth.at<float>(v0 + 1, u0), d11 = f.depth.at<float>(v0 + 1, u0 + 1);
    if (!(d00 > 0 && d01 > 0 && d10 > 0 && d11 > 0)) continue;
    const double gi = (1 - b) * ((1 - a) * d00 + a * d01) + b * ((1 - a) * d10 + a * d11);
    const double e = c.z() - gi;
    if (e > occluded_m) continue;  // hidden behind the visible surface
    errs.push_back(std::abs(e));
    if (std::abs(e) > off_band) ++off;
    ++hits.at<int>(v, u);
  }
  Consistency r;
  r.landed = errs.size();
  if (errs.empty()) return r;
  std::sort(errs.begin(), errs.end());
  r.median_err = errs[errs.size() / 2];
  r.p99_err = errs[static_cast<std::size_t>(0.99 * (errs.size() - 1))];
  r.frac_off = static_cast<double>(off) / static_cast<double>(errs.size());
  r.points_per_pixel = static_cast<double>(errs.size()) / std::max(1, cv::countNonZero(hits));
  return r;
}

// A pose perturbed by a small random rotation (radians, sigma per axis) and translation (metres).
inline SE3 Jitter(const SE3& T, std::mt19937& rng, double rot_sigma, double trans_sigma) {
  std::normal_distribution<double> n(0, 1);
  SE3::Tangent xi;
  xi << trans_sigma * n(rng), trans_sigma * n(rng), trans_sigma * n(rng), rot_sigma * n(rng), rot_sigma * n(rng),
      rot_sigma * n(rng);
  return T * SE3::Exp(xi);
}

// Gradient energy of the mosaic rendered from `view` and of the scene's image of that view, over
// the pixels both cover; also the mean absolute grey error of the render.
struct Sharpness {
  double mosaic = 0, reference = 0, ratio = 0, mean_abs_err = 0;
};
inline Sharpness MeasureSharpness(const TemplateMap& map, const GtFrame& view, const CameraIntrinsics& K) {
  auto r = map.Render(K, view.T_wc);
  if (!r.ok()) throw Error(r.status());
  cv::Mat mask = (r->depth_m > 0) & (view.depth > 0);
  Sharpness s;
  s.mosaic = GradientEnergy(r->color_bgr8, mask).value();
  s.reference = GradientEnergy(view.color, mask).value();
  s.ratio = s.mosaic / s.reference;
  cv::Mat g1, g2, d;
  cv::cvtColor(r->color_bgr8, g1, cv::COLOR_BGR2GRAY);
  cv::cvtColor(view.color, g2, cv::COLOR_BGR2GRAY);
  cv::absdiff(g1, g2, d);
  s.mean_abs_err = cv::mean(d, mask)[0];
  return s;
}

}  // namespace nrslam::test::mosaic
