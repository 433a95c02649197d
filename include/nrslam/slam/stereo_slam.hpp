// nrslam: stereo non-rigid SLAM (EMDQ-SLAM, pipeline 1 of design/PIPELINES.md), frame by frame.
//
// State: world = the left camera at the first frame that initialised the template. The camera at
// time t is (R_t, t_t), world -> camera; T_world_camera is its inverse. Deformation is carried by
// the nodes of a DeformationGraph with canonical positions x_i0 and displacements d_i,t (world
// frame, metres): a canonical point x_0 is seen at x_c = R_t (x_0 + sum_i w_i(x_0) d_i,t) + t_t.
//
// Per frame:
//   1. stereo depth of the left image (StereoMatcher), unless ProcessDepth() is given depth;
//   2. feature matches between the reference frame (the last tracked frame) and this one, lifted
//      to 3D with both depth maps;
//   3. EMDQ on the 3D matches: a deformation field and per-match inlier decisions and errors e_m;
//   4. the field moves every node whose field uncertainty is low (nodes out of view keep their
//      displacement); a least-squares rigid fit of the moved nodes (SVD, det +1) splits rigid from
//      non-rigid motion: R_{t+1} = R_rel R_t, t_{t+1} = R_rel t_t + t_rel and
//      d_{i,t+1} = d_{i,t} + R_{t+1}^T (x^c_{i,t+1} - (R_rel x^c_{i,t} + t_rel));
//   5. refinement of the pose and all displacements (Ceres, or Gauss-Newton/PCG on the device):
//      match edges (canonical positions from frame t and from t+1 agree, weight 1/(e_m + 1), Huber)
//      plus ARAP edges between neighbouring nodes (design/PIPELINES.md step 6 and
//      src/core/slam/refine_problem.hpp);
//   6. template growth: pixels no template point reaches become template points, and nodes are
//      added where they are not covered (new nodes take the displacement of their neighbours).
// Tracking status: kLost when the frame cannot be placed (too few matches, low EMDQ inlier ratio,
// no nodes in view, implausible motion, depth missing); the pose is then the last good one.
// Relocalisation (same world frame): a frame that cannot be placed against the last tracked frame
// is matched against the stored keyframes (SlamTrackingOptions::relocalisation_keyframes: tracked
// frames that moved far enough from the previous keyframe) and tracked against the ones that share
// the most matches with it; a frame no reference places is lost. kDegraded when tracking worked but
// a warning threshold was crossed or the refinement was rejected. Thresholds are documented
// defaults (docs/stereo_slam.md).
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <memory>
#include <opencv2/core.hpp>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/deformation/deformation_graph.hpp"
#include "nrslam/emdq/emdq.hpp"
#include "nrslam/export.hpp"
#include "nrslam/features/feature_matcher.hpp"
#include "nrslam/mosaic/template_map.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"

namespace nrslam {

enum class TrackingStatus { kOk, kDegraded, kLost };
NRSLAM_EXPORT std::string_view ToString(TrackingStatus s);  // "ok", "degraded", "lost"

// The three variants of the accuracy study; each differs from kFull by one switch.
enum class SlamVariant {
  kFull,        // EMDQ tracking, then refinement
  kEmdqOnly,    // refinement off
  kRefineOnly,  // EMDQ off: refinement initialised from the previous frame, all matches, Huber
};
NRSLAM_EXPORT std::string_view ToString(SlamVariant v);  // "full", "emdq-only", "refine-only"
NRSLAM_EXPORT Expected<SlamVariant> ParseSlamVariant(std::string_view text);

// Linear solver of the refinement.
enum class RefineSolver {
  kAuto,                   // by the context: kGaussNewtonCholesky on the CPU backend,
                           // kGaussNewtonPcg on CUDA so that the refinement stays on the GPU
  kCeresCgnr,              // Ceres, CGNR with Jacobi preconditioner
  kCeresEigenSparse,       // Ceres, SPARSE_NORMAL_CHOLESKY with Eigen's sparse Cholesky
  kCeresSuiteSparse,       // Ceres, SPARSE_NORMAL_CHOLESKY with SuiteSparse (CHOLMOD)
  kGaussNewtonPcg,         // nrslam's Gauss-Newton / PCG (the CUDA backend's solver), when built in
  kGaussNewtonCholesky,    // nrslam's Gauss-Newton with an exact sparse Cholesky step (CPU backend only;
                           // the same steps as Ceres' sparse normal Cholesky at a fraction of the cost)
};
NRSLAM_EXPORT std::string_view ToString(RefineSolver s);
NRSLAM_EXPORT Expected<RefineSolver> ParseRefineSolver(std::string_view text);
// The solver kAuto stands for on ctx (others are returned unchanged).
NRSLAM_EXPORT RefineSolver ResolveRefineSolver(RefineSolver s, const Context& ctx);

struct NRSLAM_EXPORT SlamTrackingOptions {
  // Depths outside (min_depth, max_depth) are no depth, metres. 0 <= min < max.
  double min_depth = 0.01;
  double max_depth = 0.5;
  // Share of valid depth pixels below which the frame is lost ("depth missing"). In [0, 1).
  double min_depth_fraction = 0.02;
  // Lifted 3D matches below this: lost ("too few matches"). >= EmdqOptions.min_inliers.
  int min_matches = 20;
  // EMDQ inliers / matches below min_inlier_ratio: lost; below degraded_inlier_ratio: degraded.
  // 0 <= min_inlier_ratio <= degraded_inlier_ratio <= 1.
  double min_inlier_ratio = 0.2;
  double degraded_inlier_ratio = 0.4;
  // Nodes whose EMDQ field uncertainty sigma^2(x) exceeds uncertainty_gate * H^2 (H: EMDQ's
  // inlier threshold) are out of reach of the matches: they keep their displacement. > 0.
  double uncertainty_gate = 1.0;
  // Fewer nodes than this inside the gate and the view: lost ("no nodes in view"). >= 3.
  int min_tracked_nodes = 4;
  // A frame whose pose jumps more than this from the reference frame is rejected as lost
  // ("implausible motion"), metres and degrees. > 0.
  double max_translation_step = 0.03;
  double max_rotation_step_deg = 20.0;
  // Rigid/non-rigid split: the rigid fit of the moved nodes is re-weighted (IRLS from the
  // least-squares fit, Tukey biweight with this scale, metres; 5 passes) so that a local deformation
  // is not taken for camera motion. 0 = the plain least-squares fit of the seed. >= 0
  double rigid_fit_robust_scale = 1e-3;
  // Which node positions the rigid fit maps onto the moved nodes x^c_{i,t+1}:
  //   false (the seed): x^c_{i,t} = R_t (x_i0 + d_i,t) + t_t, the nodes as they were at t. Each frame's
  //     split is then relative to the last, and any deformation increment the fit takes for camera
  //     motion accumulates in the pose (a rising bump tilts the camera frame after frame);
  //   true (anchored): R_t x_i0 + t_t, the canonical nodes under the current pose. The fitted motion
  //     then equals the robust rigid alignment of the canonical nodes with the moved ones, so split
  //     errors do not accumulate. The pose and displacement updates are eq. 3 and the corrected eq. 4
  //     either way (they reproduce x^c_{i,t+1} exactly for any fitted motion).
  bool anchored_split = true;
  // Relocalisation keyframes. A frame tracked with status kOk becomes a keyframe when its camera is
  // at least keyframe_min_translation (metres) or keyframe_min_rotation_deg from the newest
  // keyframe's (the first frame is one); the oldest is dropped beyond relocalisation_keyframes.
  // A keyframe keeps that frame's features, a copy of its depth map, its pose and node
  // displacements (at 640 x 480 about 1.3 MB on the host; native ORB sets on CUDA also keep their
  // device descriptors). When a frame with depth cannot be placed against the last tracked frame,
  // every 4th of its features is matched against each keyframe but that one (a ranking probe; a
  // candidate needs 4 x its probe matches >= min_matches), and full tracking (all features, EMDQ,
  // rigid split, refinement, every loss check) is tried against the relocalisation_candidates
  // candidates with the most probe matches; the first that places the frame becomes its reference.
  // Tracked nodes then start from the keyframe's displacements, the others keep their current ones.
  // Errors (not lost frames) in an attempt propagate as on the normal path. 0 keyframes: lost frames
  // are retried against the last tracked frame only (1 is nearly the same: the only keyframe is
  // often the last tracked frame, which the ranking skips). >= 0
  int relocalisation_keyframes = 8;
  double keyframe_min_translation = 0.005;  // > 0
  double keyframe_min_rotation_deg = 10.0;  // > 0
  int relocalisation_candidates = 2;        // >= 1
};

struct NRSLAM_EXPORT SlamRefineOptions {
  // Default by measurement (nrslam_bench --suite tracking, docs/stereo_slam.md): kAuto. On the CPU
  // backend it runs kGaussNewtonCholesky: exact Levenberg-Marquardt steps like Ceres' sparse normal
  // Cholesky (the fastest of Ceres' linear solvers here; same minimum, same accuracy on the GT
  // sequences) at about a tenth of Ceres' time (tracking bench: 1.1-1.4 against 13-14 ms), because
  // its one sparse factor is of the node graph's N x N matrix instead of the 3N x 3N block matrix.
  // (For graphs of thousands of nodes kGaussNewtonPcg is faster: docs/refine_solver.md.) On a CUDA context kAuto runs kGaussNewtonPcg
  // on the GPU (same cost as Ceres within 1 %). Ceres stays selectable and is the tests' reference.
  RefineSolver solver = RefineSolver::kAuto;
  int max_iterations = 6;        // >= 1
  // Time budget of the refinement per frame, ms (Ceres and the CPU's GN solvers stop after the
  // iteration in which it ran out; the CUDA kernel does not apply it); 0 = none. >= 0
  double max_time_ms = 0;
  double arap_weight = 1.0;      // lambda, > 0
  // Huber scale of sqrt(w_m) |r_m|, metres; 0 = plain least squares. >= 0
  double huber_delta = 0.0015;
  // mu of the displacement prior |d - d_init|^2 (removes the pose/displacement translation gauge),
  // relative to arap_weight. >= 0
  double prior_weight = 1e-3;
  // Fixed-point steps for a match's canonical position x_0 = R^T (x_c - t) - sum w_i(x_0) d_i. >= 1
  int canonical_iterations = 3;
  // Refinement is rejected (tracking kept, status degraded) when it moves the pose by more than
  // this from the tracking estimate, metres / degrees. > 0
  double max_pose_change = 0.01;
  double max_rotation_change_deg = 5.0;
  int threads = 0;               // Ceres threads; 0 = the context's thread count. >= 0
};

struct NRSLAM_EXPORT SlamTemplateOptions {
  // Template points are taken on every stride-th pixel (both axes) with valid depth. >= 1
  int stride = 8;
  // A pixel cell of cell_px x cell_px that no template point reaches becomes a new point. >= stride
  int cell_px = 8;
  // Depth fusion into the template points (the seed's planar TSDF, section 2.3; stage "fusion").
  // After the commit of each tracked frame, every template point in view is projected through the
  // pose and the deformation; where the frame's depth D at the projected pixel (bilinear when the 4
  // neighbours agree within the truncation, else the nearest pixel) lies within fusion_truncation of
  // the point's depth z along the viewing ray (this gate also skips points hidden behind a nearer
  // surface), the point moves along the ray by the weighted running average of the signed distance:
  // x_c += (D / z - 1) x_c / (w + 1), mapped to the canonical position by R^T (the displacement field
  // is taken as locally a translation), and its weight w (1 when created) grows by 1 up to
  // fusion_weight_cap. Points created this frame are not fused with their own depth.
  // false: each template point keeps the depth of the one frame that created it.
  bool fuse_depth = true;
  // Truncation band of the signed distance along the viewing ray, metres. > 0
  double fusion_truncation = 0.0025;
  // Weight cap (a new observation has weight 1; the newest observation's share never falls below
  // 1 / (cap + 1)). >= 1
  double fusion_weight_cap = 50.0;
  // Frame-to-model lifting of the reference end of the matches: after the fusion, the mean of
  // (fused depth - this frame's depth) over the points merged in each cell_px x cell_px cell,
  // interpolated bilinearly between the centres of the cells that have merges, corrects this
  // frame's depth, and the next frame's matches are lifted at their reference end with the
  // corrected depth of their pixel (reference_depth() gives the whole corrected map). Stereo
  // error has a spatially correlated, low-frequency part that changes from frame to frame; taken
  // from the template, which averages many frames, that part stays out of the frame-to-frame
  // motion (docs/stereo_slam.md: ATE 2.5 -> 0.8 mm, heartbeat). The current end keeps its own
  // stereo depth. Ignored when fuse_depth is false.
  bool fused_reference_depth = true;
};

struct NRSLAM_EXPORT StereoSlamOptions {
  StereoOptions stereo;
  FeatureMatcherOptions features;
  EmdqOptions emdq;
  DeformationGraphOptions graph;
  SlamTrackingOptions tracking;
  SlamRefineOptions refine;
  SlamTemplateOptions templ;
  // The mosaic (planar-TSDF template map with multi-band blending, docs/mosaic.md): every tracked
  // frame is merged into it through the current pose and deformation (stage "mosaic").
  TemplateMapOptions mosaic;
  bool mosaic_enabled = true;
  bool emdq_tracking = true;  // false: refine-only
  bool refinement = true;     // false: EMDQ-only

  // The defaults: ORB features spread on an 8 x 6 grid, 4-path SGM, 5 mm nodes, 4 nodes per point,
  // anchored robust rigid split, Ceres refinement with Eigen's sparse Cholesky, depth fused into the
  // template points (2.5 mm band, weight cap 50) and the reference end of the matches lifted with
  // the template-corrected depth.
  static StereoSlamOptions Default();
  // As close to seed 000 as nrslam allows: SIFT (SURF is not in Debian's OpenCV) with at most 1500
  // features and 500 matches, 5 mm nodes, Huber match edges with 1/(e_m+1) weights, ARAP edges, no
  // dense point-to-plane term, 6 iterations, depth fused into the template points (section 2.3),
  // matches lifted with stereo depth at both ends (no template-corrected reference depth).
  static StereoSlamOptions Paper();
  // Default() with the switch of a variant applied.
  static StereoSlamOptions ForVariant(SlamVariant v, const StereoSlamOptions& base = Default());
  SlamVariant variant() const;

  // Names the first bad field of any sub-struct.
  Status Validate() const;
};

// One 3D match of a frame.
struct SlamMatch {
  Eigen::Vector2d uv_ref = Eigen::Vector2d::Zero(), uv = Eigen::Vector2d::Zero();  // pixels
  Eigen::Vector3d p_ref = Eigen::Vector3d::Zero(), p = Eigen::Vector3d::Zero();    // camera frames, m
  bool inlier = false;   // EMDQ decision (refine-only: true for all)
  double error = 0;      // e_m: EMDQ squared residual / H^2 (unit-free); 0 without EMDQ
};

struct SlamStageTime {
  std::string stage;  // "stereo", "features", "lift", "emdq", "tracking", "refine", "fusion", "template", "mosaic"
  double ms = 0;
  BackendKind backend = BackendKind::kCpu;  // where the stage ran
};

// A template point created this frame, with the pixel it came from (for ground-truth lookups).
struct SlamNewPoint {
  std::int32_t index = 0;  // into StereoSlam::template_points()
  int u = 0, v = 0;
};

struct SlamRefineSummary {
  bool ran = false;
  bool accepted = false;
  double initial_cost = 0, final_cost = 0;
  int iterations = 0;
  int match_edges = 0, arap_edges = 0;
  std::string solver;
  // Where the "refine" stage's time went: host preparation (canonical positions of the matches,
  // their skinning, the problem's edges) and the solver call (for gn-pcg on CUDA: validation,
  // layout, upload, the solve kernel and the download).
  double prepare_ms = 0, solve_ms = 0;
};

struct StereoSlamFrame {
  int index = 0;                 // 0-based count of Process calls
  double timestamp = 0;
  TrackingStatus status = TrackingStatus::kLost;
  std::string reason;            // why degraded / lost; empty when ok
  bool initialised_template = false;  // this frame created the template
  SE3 T_world_camera;            // camera-to-world (the last good pose when lost)
  std::vector<Eigen::Vector3f> node_displacements;  // d_i,t, world frame, metres (host copy)
  int num_nodes = 0, nodes_added = 0;
  std::vector<SlamMatch> matches;
  int num_inliers = 0;
  SlamRefineSummary refine;
  std::vector<SlamNewPoint> new_points;
  int points_fused = 0;          // template points that merged this frame's depth (fuse_depth)
  // The frame (index) whose features this frame's matches came from: the last tracked frame, or a
  // keyframe when relocalised is true (-1: none, e.g. the first frame or depth missing).
  int reference_index = -1;
  bool relocalised = false;
  int keyframes_tried = 0;       // keyframes tracked against after the last tracked frame failed
  std::vector<SlamStageTime> timings;
  double total_ms = 0;           // sum of the stages
  BackendKind backend = BackendKind::kCpu;  // what the frame's stages ran on (cpu if any fell back)
  cv::Mat depth;                 // CV_32FC1 metres of the left image, 0 = none
};

class NRSLAM_EXPORT StereoSlam {
 public:
  // Validates the rig and options. Errors name the bad field.
  static Expected<StereoSlam> Create(const Context& ctx, const StereoRig& rig,
                                     const StereoSlamOptions& options = StereoSlamOptions::Default());
  StereoSlam(StereoSlam&&) noexcept;
  StereoSlam& operator=(StereoSlam&&) noexcept;
  ~StereoSlam();

  // One rectified stereo pair (CV_8UC3 BGR or CV_8UC1, the rig's size). Bad input (empty images,
  // wrong size or type, non-finite timestamp) is an error and leaves the state unchanged; frames
  // that cannot be tracked are a result with status kLost and a reason.
  Expected<StereoSlamFrame> Process(const cv::Mat& left, const cv::Mat& right, double timestamp);
  // The same entry under the spelling.
  Expected<StereoSlamFrame> process(const cv::Mat& left, const cv::Mat& right, double timestamp) {
    return Process(left, right, timestamp);
  }
  // With depth given (CV_32FC1 metres of the left image, 0 / NaN = none), e.g. from another
  // matcher or an RGB-D camera; skips the stereo stage.
  Expected<StereoSlamFrame> ProcessDepth(const cv::Mat& left, const cv::Mat& depth, double timestamp);

  const StereoSlamOptions& options() const;
  const StereoRig& rig() const;
  const Context& context() const;
  bool initialised() const;
  // The deformation graph (canonical nodes) and the current displacements on its backend; valid
  // once initialised().
  const DeformationGraph& graph() const;
  const Buffer<Float3>& node_displacements() const;
  // Canonical positions of the sparse tracking template (world frame, metres).
  const std::vector<Eigen::Vector3f>& template_points() const;
  // The depth the next frame's matches are lifted with at their reference end: the last tracked
  // frame's (CV_32FC1 metres, 0 = none), corrected by the fused template when
  // SlamTemplateOptions::fused_reference_depth (a corrected value outside the depth range keeps
  // the frame's); empty before the first frame. Built on each call (a diagnostic: tracking applies
  // the correction at the matches' pixels only).
  cv::Mat reference_depth() const;
  // Fusion weight of each template point (1 when created, + 1 per fused frame, capped at
  // SlamTemplateOptions::fusion_weight_cap); same order as template_points().
  const std::vector<float>& template_weights() const;
  // Frame indices of the stored relocalisation keyframes, oldest first.
  std::vector<int> keyframe_indices() const;
  // Current (deformed) world positions x_0 + sum_i w_i d_i of all template points.
  Expected<std::vector<Eigen::Vector3f>> DeformedTemplatePoints() const;
  // The same for any canonical points (world frame, metres), e.g. the mosaic's; empty before
  // initialised(). Errors: non-finite points (index named).
  Expected<std::vector<Eigen::Vector3f>> DeformPoints(std::span<const Eigen::Vector3f> canonical) const;
  // The mosaic, nullptr when mosaic_enabled is false or before the first tracked frame.
  const TemplateMap* mosaic() const;

 private:
  struct Impl;
  explicit StereoSlam(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam
