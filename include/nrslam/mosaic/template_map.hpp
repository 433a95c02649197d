// nrslam: the template map of pipeline 1 (EMDQ-SLAM, seed 000 section 2.3): a point-based mosaic of
// the canonical (time-0) surface, merged frame by frame with a planar TSDF and coloured by
// incremental multi-band blending.
//
// Each template point p keeps a canonical world position x_p0, a unit normal, three colour bands
// B_k (high, mid, low spatial frequency; BGR floats, summing to the colour), a blending weight W^p
// (Brown & Lowe's confidence of the best view so far), a TSDF weight and a footprint radius.
//
// Integrate() with a frame (colour, depth, intrinsics, pose T_world_camera and optionally a
// deformation graph with node displacements d_i):
//   1. every point moves to its deformed world position x_p = x_p0 + sum_i w_i^p d_i (skinning of
//      DeformationGraph::ComputeSkinning, cached, extended for new points, recomputed when the node
//      count changes) and is projected into the image; a z-buffer keeps the nearest point per pixel;
//   2. a z-buffer winner whose pixel has depth D with |D - z_p| < truncation is merged: the point
//      moves along its viewing ray by the weighted running average of the signed distance
//      (planar TSDF), its normal is averaged, its TSDF weight grows up to weight_cap;
//   3. colours (multi-band, the seed's eq. 7): per band k,
//        B_k^p <- (1 - W_k^I) B_k^p + W_k^I B_k^I,   W_k^I = W_max^I * g_{sigma_k},
//      W_max^I = [W^I > W^T] with W^T the template's weight rendered into the view, then
//      W^p <- max(W^p, W^I). Linear blending (the ablation) keeps one colour, a running average
//      weighted by W^I;
//   4. pixels with depth that no template point reaches (none lands there, or none within
//      coverage_radius_px whose depth agrees) become new points; their canonical position solves
//      x_0 + sum_i w_i(x_0) d_i = x_w by fixed-point iterations.
// All point arrays live in Buffers of the context's backend (device memory on CUDA; nothing is
// copied to the host per frame except a few counters). Capacity grows geometrically.
#pragma once

#include <array>
#include <cstddef>
#include <memory>
#include <opencv2/core/mat.hpp>
#include <string>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"
#include "nrslam/io/ply.hpp"

namespace nrslam {

class DeformationGraph;

enum class ColorBlending {
  kMultiBand,  // three bands, Brown & Lowe weights, the seed's eq. 7
  kLinear,     // one colour, running average weighted by the Brown & Lowe confidence (ablation)
};
NRSLAM_EXPORT std::string_view ToString(ColorBlending b);

struct NRSLAM_EXPORT TemplateMapOptions {
  // TSDF truncation band along the viewing ray, metres (seed: 2-3 mm at ~100 mm). > 0.
  double truncation_m = 0.0025;
  // TSDF weights are capped here (a new observation has weight 1). >= 1.
  double weight_cap = 50.0;
  ColorBlending blending = ColorBlending::kMultiBand;
  // Band k's weight map W_max is blurred with band_sigmas_px[k]; the image is split into bands by
  // Gaussian blurs with band_sigmas_px[0] and band_sigmas_px[1]:
  //   B_0 = I - I*g_0 (high), B_1 = I*g_0 - I*g_1 (mid), B_2 = I*g_1 (low).
  // Pixels; strictly increasing, > 0, <= 16.
  std::array<double, 3> band_sigmas_px = {1.5, 3.0, 6.0};
  // true: per-pixel confidence W^I of Brown & Lowe, w(u) w(v) with w falling linearly from 1 at the
  // image centre to 0 at the border; false: W^I = 1 everywhere (multi-band then keeps the first view).
  bool border_confidence = true;
  // A pixel is covered (gets no new point) when a z-buffer winner of its 3x3 neighbourhood projects
  // within this distance of its centre and agrees with its depth within the truncation. This keeps
  // the density at most about one point per pixel. Pixels; in [0.5, 1.5].
  double coverage_radius_px = 1.0;
  // Capacity reserved at Create, and the most points the map holds (further new points are dropped
  // and counted in IntegrationStats::points_dropped). initial_capacity >= 1, max_points >= 1.
  std::size_t initial_capacity = std::size_t{1} << 18;
  std::size_t max_points = std::size_t{40} << 20;
  // Fixed-point iterations of the canonical position of a new point under deformation. In [0, 10].
  // Each costs a skinning of the new points; on the 60-frame renderer sequence of nrslam_stereo_slam
  // 1 and 3 iterations give the same mosaic tracking error (0.366 vs 0.369 mm mean), 0 is worse
  // (0.313 vs 0.301 mm surface error), so 1 is the default.
  int canonical_iterations = 1;
  // Depths outside [min_depth_m, max_depth_m] are treated as missing. 0 < min < max.
  double min_depth_m = 0.005;
  double max_depth_m = 2.0;
  // Render(): a point splats a disc of radius splat_scale * its footprint (its pixel size where it
  // was seen nearest), at least the nearest pixel, at most max_splat_px pixels; among the points
  // within the truncation band of the nearest depth, the one nearest the pixel centre wins, so
  // larger discs fill holes without blurring. Keep it >= coverage_radius_px (the spacing the map
  // allows between points is up to about 1.4 coverage radii). > 0.
  double splat_scale = 1.1;
  double max_splat_px = 8.0;

  Status Validate() const;
};

// What one Integrate() did.
struct IntegrationStats {
  std::size_t points_before = 0;
  std::size_t projected = 0;       // points in front of the camera inside the image
  std::size_t merged = 0;          // z-buffer winners merged into the TSDF
  std::size_t color_updated = 0;   // merged points whose colour changed (W_max or W_k > 0)
  std::size_t conflicts = 0;       // winners in front of the observed surface by more than the band
  std::size_t points_added = 0;
  std::size_t points_dropped = 0;  // new points not added because max_points was reached
  std::size_t points_after = 0;
  double ms_total = 0;
};

// A render of the template: colour (CV_8UC3, BGR; black where nothing), depth (CV_32FC1 metres,
// 0 where nothing) and the index of the point seen at each pixel (CV_32SC1, -1 where nothing).
struct TemplateRender {
  cv::Mat color_bgr8;
  cv::Mat depth_m;
  cv::Mat point_index;
};

class NRSLAM_EXPORT TemplateMap {
 public:
  static Expected<TemplateMap> Create(const Context& ctx, const TemplateMapOptions& options = {});

  TemplateMap(TemplateMap&&) noexcept;
  TemplateMap& operator=(TemplateMap&&) noexcept;
  ~TemplateMap();

  // Merges one frame. color_bgr8: CV_8UC3; depth_m: CV_32FC1 z-depth of the same pixels, metres,
  // 0 (or non-finite, or outside [min_depth_m, max_depth_m]) = no depth; both K.width x K.height.
  // graph == nullptr: rigid (no deformation). Otherwise node_displacements (graph->num_nodes()
  // entries, in the memory of this map's backend) are the d_i. Errors name the bad argument.
  Status Integrate(const cv::Mat& color_bgr8, const cv::Mat& depth_m, const CameraIntrinsics& K,
                   const SE3& T_world_camera, const DeformationGraph* graph = nullptr,
                   const Buffer<Float3>* node_displacements = nullptr);

  // The template seen from a camera (deformed by graph / displacements when given): points splat
  // discs, nearest depth wins, within the truncation band the point nearest the pixel centre.
  Expected<TemplateRender> Render(const CameraIntrinsics& K, const SE3& T_world_camera,
                                  const DeformationGraph* graph = nullptr,
                                  const Buffer<Float3>* node_displacements = nullptr) const;

  // Canonical positions x_p0 (world frame of the poses, metres), unit normals, colours (the sum of
  // the bands, rounded), and scalars "tsdf_weight", "color_weight". Host copy.
  Expected<PointCloud> ToPointCloud() const;
  // Writes ToPointCloud() as PLY (nrslam/io/ply.hpp).
  Status ExportPly(const std::string& path, const io::PlyWriteOptions& options = {}) const;
  // A triangle mesh over the canonical points, built from a render of the undeformed template
  // from `view` (pixel neighbours whose depths agree within the truncation become triangles).
  // Vertices are the template points seen in that view. Good for height-field-like mosaics.
  Status ExportMeshPly(const std::string& path, const CameraIntrinsics& K, const SE3& T_world_view,
                       const io::PlyWriteOptions& options = {}) const;

  // Forgets the cached skinning (call after the graph was rebuilt or its nodes moved).
  void InvalidateSkinning();
  // Removes every point (keeps the capacity).
  void Clear();

  std::size_t size() const;
  std::size_t capacity() const;
  // How often the point arrays were reallocated (grows like log(size)).
  int num_reallocations() const;
  const IntegrationStats& last_stats() const;
  const TemplateMapOptions& options() const;
  const Context& context() const;

  // Point arrays in the backend's memory (size() elements each). Colour bands are BGR floats,
  // 0..255 summed over the bands.
  const Buffer<Float3>& canonical_positions() const;
  const Buffer<Float3>& canonical_normals() const;
  const Buffer<Float3>& color_band(int k) const;

  class Impl;

 private:
  explicit TemplateMap(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// Sharpness: the sum of squared Sobel gradients of the grey image (0..255) over the pixels where
// `mask` (CV_8UC1, nonzero = use; empty = all) is set, eroded by one pixel, divided by the number of
// such pixels. Accepts CV_8UC3 (BGR) or CV_8UC1.
NRSLAM_EXPORT Expected<double> GradientEnergy(const cv::Mat& image, const cv::Mat& mask = cv::Mat());

}  // namespace nrslam
