#include "nrslam/slam/stereo_slam.hpp"

#include <Eigen/Geometry>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <deque>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include "slam/ceres_refine.hpp"
#include "slam/refine_problem.hpp"
#include "slam/rigid_fit.hpp"
#include "slam/slam_solver.hpp"
#include "slam/tracking_update.hpp"
#include "context_impl.hpp"
#include "kernels/mosaic_kernels.hpp"
#include "validate.hpp"

namespace nrslam {

std::string_view ToString(TrackingStatus s) {
  switch (s) {
    case TrackingStatus::kOk: return "ok";
    case TrackingStatus::kDegraded: return "degraded";
    case TrackingStatus::kLost: return "lost";
  }
  return "unknown";
}

std::string_view ToString(SlamVariant v) {
  switch (v) {
    case SlamVariant::kFull: return "full";
    case SlamVariant::kEmdqOnly: return "emdq-only";
    case SlamVariant::kRefineOnly: return "refine-only";
  }
  return "unknown";
}

Expected<SlamVariant> ParseSlamVariant(std::string_view text) {
  for (SlamVariant v : {SlamVariant::kFull, SlamVariant::kEmdqOnly, SlamVariant::kRefineOnly})
    if (text == ToString(v)) return v;
  return InvalidArgument("unknown SLAM variant '" + std::string(text) + "' (full, emdq-only, refine-only)");
}

std::string_view ToString(RefineSolver s) {
  switch (s) {
    case RefineSolver::kAuto: return "auto";
    case RefineSolver::kCeresCgnr: return "ceres-cgnr";
    case RefineSolver::kCeresEigenSparse: return "ceres-eigen-sparse";
    case RefineSolver::kCeresSuiteSparse: return "ceres-suitesparse";
    case RefineSolver::kGaussNewtonPcg: return "gn-pcg";
    case RefineSolver::kGaussNewtonCholesky: return "gn-cholesky";
  }
  return "unknown";
}

Expected<RefineSolver> ParseRefineSolver(std::string_view text) {
  for (RefineSolver s : {RefineSolver::kAuto, RefineSolver::kCeresCgnr, RefineSolver::kCeresEigenSparse,
                         RefineSolver::kCeresSuiteSparse, RefineSolver::kGaussNewtonPcg,
                         RefineSolver::kGaussNewtonCholesky})
    if (text == ToString(s)) return s;
  return InvalidArgument("unknown refinement solver '" + std::string(text) +
                         "' (auto, ceres-cgnr, ceres-eigen-sparse, ceres-suitesparse, gn-pcg, gn-cholesky)");
}

RefineSolver ResolveRefineSolver(RefineSolver s, const Context& ctx) {
  if (s != RefineSolver::kAuto) return s;
  return ctx.backend() == BackendKind::kCuda ? RefineSolver::kGaussNewtonPcg : RefineSolver::kGaussNewtonCholesky;
}

StereoSlamOptions StereoSlamOptions::Default() {
  StereoSlamOptions o;
  o.graph.node_spacing = 0.005;
  o.graph.nodes_per_point = 4;
  o.features.grid_cols = 8;  // features spread over the image: every node needs matches near it
  o.features.grid_rows = 6;
  return o;
}

StereoSlamOptions StereoSlamOptions::Paper() {
  StereoSlamOptions o = Default();
  o.features.type = FeatureType::kSift;
  o.features.max_features = 1500;
  o.features.max_matches = 500;
  o.features.grid_cols = o.features.grid_rows = 0;
  o.refine.max_iterations = 6;
  o.tracking.rigid_fit_robust_scale = 0;  // the seed's plain least-squares split, frame to frame
  o.tracking.anchored_split = false;
  o.templ.fuse_depth = true;  // section 2.3: each frame's depth is merged into the template (planar TSDF)
  o.templ.fused_reference_depth = false;  // the seed lifts both ends of a match with stereo depth
  return o;
}

StereoSlamOptions StereoSlamOptions::ForVariant(SlamVariant v, const StereoSlamOptions& base) {
  StereoSlamOptions o = base;
  o.emdq_tracking = v != SlamVariant::kRefineOnly;
  o.refinement = v != SlamVariant::kEmdqOnly;
  return o;
}

SlamVariant StereoSlamOptions::variant() const {
  if (!emdq_tracking) return SlamVariant::kRefineOnly;
  if (!refinement) return SlamVariant::kEmdqOnly;
  return SlamVariant::kFull;
}

Status StereoSlamOptions::Validate() const {
  NRSLAM_RETURN_IF_ERROR(stereo.Validate());
  NRSLAM_RETURN_IF_ERROR(features.Validate());
  NRSLAM_RETURN_IF_ERROR(emdq.Validate());
  NRSLAM_RETURN_IF_ERROR(graph.Validate());
  if (mosaic_enabled) NRSLAM_RETURN_IF_ERROR(mosaic.Validate());
  if (!emdq_tracking && !refinement)
    return InvalidArgument("StereoSlamOptions: emdq_tracking and refinement are both off: nothing would track");
  {
    constexpr const char* kOwner = "StereoSlamOptions";
    NRSLAM_CHECK_OPTION(kOwner, tracking.min_depth, tracking.min_depth >= 0 && std::isfinite(tracking.min_depth), ">= 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.max_depth, tracking.max_depth > tracking.min_depth && std::isfinite(tracking.max_depth), "> min_depth");
    NRSLAM_CHECK_OPTION(kOwner, tracking.min_depth_fraction, tracking.min_depth_fraction >= 0 && tracking.min_depth_fraction < 1, "in [0, 1)");
    NRSLAM_CHECK_OPTION(kOwner, tracking.min_matches, tracking.min_matches >= emdq.min_inliers, ">= EmdqOptions.min_inliers");
    NRSLAM_CHECK_OPTION(kOwner, tracking.min_inlier_ratio, tracking.min_inlier_ratio >= 0 && tracking.min_inlier_ratio <= 1, "in [0, 1]");
    NRSLAM_CHECK_OPTION(kOwner, tracking.degraded_inlier_ratio,
                        tracking.degraded_inlier_ratio >= tracking.min_inlier_ratio && tracking.degraded_inlier_ratio <= 1,
                        "in [min_inlier_ratio, 1]");
    NRSLAM_CHECK_OPTION(kOwner, tracking.uncertainty_gate, tracking.uncertainty_gate > 0 && std::isfinite(tracking.uncertainty_gate), "> 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.min_tracked_nodes, tracking.min_tracked_nodes >= 3, ">= 3");
    NRSLAM_CHECK_OPTION(kOwner, tracking.max_translation_step, tracking.max_translation_step > 0, "> 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.max_rotation_step_deg, tracking.max_rotation_step_deg > 0, "> 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.relocalisation_keyframes, tracking.relocalisation_keyframes >= 0, ">= 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.keyframe_min_translation,
                        tracking.keyframe_min_translation > 0 && std::isfinite(tracking.keyframe_min_translation), "> 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.keyframe_min_rotation_deg,
                        tracking.keyframe_min_rotation_deg > 0 && std::isfinite(tracking.keyframe_min_rotation_deg), "> 0");
    NRSLAM_CHECK_OPTION(kOwner, tracking.relocalisation_candidates, tracking.relocalisation_candidates >= 1, ">= 1");
    NRSLAM_CHECK_OPTION(kOwner, tracking.rigid_fit_robust_scale, tracking.rigid_fit_robust_scale >= 0 && std::isfinite(tracking.rigid_fit_robust_scale), ">= 0");
  }
  {
    constexpr const char* kOwner = "StereoSlamOptions";
    NRSLAM_CHECK_OPTION(kOwner, refine.max_iterations, refine.max_iterations >= 1, ">= 1");
    NRSLAM_CHECK_OPTION(kOwner, refine.max_time_ms, refine.max_time_ms >= 0 && std::isfinite(refine.max_time_ms), ">= 0");
    NRSLAM_CHECK_OPTION(kOwner, refine.arap_weight, refine.arap_weight > 0 && std::isfinite(refine.arap_weight), "> 0");
    NRSLAM_CHECK_OPTION(kOwner, refine.huber_delta, refine.huber_delta >= 0 && std::isfinite(refine.huber_delta), ">= 0");
    NRSLAM_CHECK_OPTION(kOwner, refine.prior_weight, refine.prior_weight >= 0 && std::isfinite(refine.prior_weight), ">= 0");
    NRSLAM_CHECK_OPTION(kOwner, refine.canonical_iterations, refine.canonical_iterations >= 1, ">= 1");
    NRSLAM_CHECK_OPTION(kOwner, refine.max_pose_change, refine.max_pose_change > 0, "> 0");
    NRSLAM_CHECK_OPTION(kOwner, refine.max_rotation_change_deg, refine.max_rotation_change_deg > 0, "> 0");
    NRSLAM_CHECK_OPTION(kOwner, refine.threads, refine.threads >= 0, ">= 0");
  }
  {
    constexpr const char* kOwner = "StereoSlamOptions";
    NRSLAM_CHECK_OPTION(kOwner, templ.stride, templ.stride >= 1, ">= 1");
    NRSLAM_CHECK_OPTION(kOwner, templ.cell_px, templ.cell_px >= templ.stride, ">= stride");
    NRSLAM_CHECK_OPTION(kOwner, templ.fusion_truncation,
                        templ.fusion_truncation > 0 && std::isfinite(templ.fusion_truncation), "> 0");
    NRSLAM_CHECK_OPTION(kOwner, templ.fusion_weight_cap,
                        templ.fusion_weight_cap >= 1 && std::isfinite(templ.fusion_weight_cap), ">= 1");
  }
  return Status::Ok();
}

namespace {

using Clock = std::chrono::steady_clock;
double MsSince(Clock::time_point t0) { return std::chrono::duration<double, std::milli>(Clock::now() - t0).count(); }

struct Pose {  // world -> camera
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  Eigen::Vector3d Apply(const Eigen::Vector3d& x) const { return R * x + t; }
  SE3 T_world_camera() const { return SE3(Eigen::Matrix3d(R.transpose()), Eigen::Vector3d(-R.transpose() * t)); }
};

// Host copy of a skinning.
struct HostSkinning {
  int k = 0;
  std::size_t num_nodes = 0;
  std::vector<std::int32_t> ids;
  std::vector<float> w;
};

Expected<HostSkinning> SkinHost(const DeformationGraph& g, std::span<const Eigen::Vector3f> pts) {
  // On the host whatever the backend: the template lives in host memory, and on a CUDA context a
  // device round trip per call (several per frame) cost more than the skinning itself.
  HostSkinning h;
  h.k = g.options().nodes_per_point;
  h.num_nodes = static_cast<std::size_t>(g.num_nodes());
  if (pts.empty()) return h;
  NRSLAM_RETURN_IF_ERROR(g.ComputeSkinningOnHost(pts, &h.ids, &h.w));
  return h;
}

Eigen::Vector3d Displacement(const HostSkinning& s, std::size_t p, const std::vector<Float3>& d) {
  Eigen::Vector3d o = Eigen::Vector3d::Zero();
  for (int k = 0; k < s.k; ++k) {
    const std::int32_t id = s.ids[p * s.k + k];
    if (id < 0) continue;
    const float w = s.w[p * s.k + k];
    o += w * Eigen::Vector3d(d[id].x, d[id].y, d[id].z);
  }
  return o;
}

// The reference depth's correction by the fused template (SlamTemplateOptions::fused_reference_depth):
// the mean (fused depth - frame depth) of the points merged in each cs x cs pixel cell, read at a
// pixel by bilinear interpolation between cell centres over the cells that have merges
// (normalised; borders replicate). Empty: no correction.
struct DepthCorrection {
  int cs = 0, gw = 0, gh = 0;
  std::vector<float> mean;  // per cell, 0 where none
  std::vector<float> has;   // 1 where the cell has merges
  bool empty() const { return mean.empty(); }
  // The correction at pixel (u, v), and whether any cell near it had merges.
  bool At(int u, int v, float* c) const {
    const float fx = (u + 0.5f) / cs - 0.5f, fy = (v + 0.5f) / cs - 0.5f;
    const int x0 = static_cast<int>(std::floor(fx)), y0 = static_cast<int>(std::floor(fy));
    const float a = fx - x0, b = fy - y0;
    float num = 0, den = 0;
    for (int dy = 0; dy < 2; ++dy)
      for (int dx = 0; dx < 2; ++dx) {
        const int x = std::clamp(x0 + dx, 0, gw - 1), y = std::clamp(y0 + dy, 0, gh - 1);
        const float w = (dx ? a : 1 - a) * (dy ? b : 1 - b);
        num += w * mean[y * gw + x];
        den += w * has[y * gw + x];
      }
    if (!(den > 1e-3f)) return false;
    *c = num / den;
    return true;
  }
  // Depth z read at pixel (u, v), corrected: z + At(u, v) when a cell near it had merges and the
  // result lies in (zmin, zmax), else z unchanged.
  double Corrected(double z, int u, int v, double zmin, double zmax) const {
    float c = 0;
    if (!At(u, v, &c)) return z;
    const double zc = z + c;
    return zc > zmin && zc < zmax ? zc : z;
  }
};

double RotationAngleDeg(const Eigen::Matrix3d& R) {
  const double c = std::clamp((R.trace() - 1.0) / 2.0, -1.0, 1.0);
  return std::acos(c) * 180.0 / M_PI;
}

}  // namespace

struct StereoSlam::Impl {
  Context ctx;
  StereoRig rig;
  StereoSlamOptions opt;
  std::optional<StereoMatcher> stereo;
  std::optional<TemplateMap> mosaic;
  FeatureMatcher features;
  Emdq emdq;
  slam::SlamSolver solver;

  int frames = 0;
  bool initialised = false;
  std::optional<DeformationGraph> graph;
  std::vector<Float3> disp;            // host copy of the displacements
  Buffer<Float3> disp_dev;             // the same on the graph's backend
  std::vector<Eigen::Vector3f> tmpl;   // template canonical positions
  std::vector<float> tmpl_w;           // their fusion weights
  HostSkinning tmpl_skin;
  Pose pose;                           // last good pose
  BackendKind refine_backend = BackendKind::kCpu;  // where the last refinement ran

  // A tracking reference: a frame's features, depth (and its correction by the fused template;
  // empty: none), pose and node displacements.
  struct Reference {
    int index = -1;  // the frame's index
    FeatureSet features;
    cv::Mat depth;
    DepthCorrection correction;
    Pose pose;
    std::vector<Float3> disp;
  };
  Reference ref;                       // the last frame that was tracked
  std::deque<Reference> keyframes;     // relocalisation keyframes, oldest first
  // This frame's features, detected once and shared by the relocalisation attempts.
  std::optional<FeatureSet> frame_features;
  std::vector<std::int32_t> cell_of;  // GrowTemplate's work buffer
  std::vector<std::int32_t> fuse_cell;  // FuseDepth's work buffers
  std::vector<float> fuse_residual;

  Impl(Context c, const StereoRig& r, const StereoSlamOptions& o, FeatureMatcher f, Emdq e, slam::SlamSolver s)
      : ctx(std::move(c)), rig(r), opt(o), features(std::move(f)), emdq(std::move(e)), solver(std::move(s)) {}

  Status UploadDisplacements() { return disp_dev.Upload(std::span<const Float3>(disp)); }

  // Canonical position of a world point under the current field: x_0 = x_w - sum_i w_i(x_0) d_i.
  Expected<std::vector<Eigen::Vector3f>> Canonicalise(const std::vector<Eigen::Vector3f>& world,
                                                      const std::vector<Float3>& d, int iterations,
                                                      HostSkinning* skin_out) {
    // x0 <- world - D(x0), `iterations` times from x0 = world, then the skinning of the final x0:
    // one parallel pass over the points (DeformationGraph::InverseWarpOnHost).
    std::vector<Eigen::Vector3f> x0;
    HostSkinning skin;
    skin.k = graph->options().nodes_per_point;
    skin.num_nodes = static_cast<std::size_t>(graph->num_nodes());
    NRSLAM_RETURN_IF_ERROR(graph->InverseWarpOnHost(world, d, iterations, &x0, &skin.ids, &skin.w));
    if (skin_out) *skin_out = std::move(skin);
    return x0;
  }

  // Valid template pixels of a depth map on the stride grid, as camera points.
  void SamplePixels(const cv::Mat& depth, int stride, std::vector<Eigen::Vector3f>* pts,
                    std::vector<SlamNewPoint>* pix, const cv::Mat* occupied, int cell) const {
    const CameraIntrinsics& K = rig.left;
    for (int v = stride / 2; v < depth.rows; v += stride)
      for (int u = stride / 2; u < depth.cols; u += stride) {
        if (occupied && occupied->at<std::uint8_t>(v / cell, u / cell)) continue;
        const float z = depth.at<float>(v, u);
        if (!(z > 0)) continue;
        pts->push_back(K.Unproject(u, v, z).cast<float>());
        pix->push_back({0, u, v});
      }
  }

  Status Initialise(const cv::Mat& depth, StereoSlamFrame* out) {
    std::vector<Eigen::Vector3f> pts;
    std::vector<SlamNewPoint> pix;
    SamplePixels(depth, opt.templ.stride, &pts, &pix, nullptr, 1);
    auto g = DeformationGraph::Build(ctx, pts, opt.graph);
    if (!g.ok()) return g.status();
    graph.emplace(std::move(g).value());
    disp.assign(graph->num_nodes(), Float3{});
    auto b = Buffer<Float3>::Create(graph->context(), disp.size());
    if (!b.ok()) return b.status();
    disp_dev = std::move(b).value();
    NRSLAM_RETURN_IF_ERROR(UploadDisplacements());
    tmpl = pts;  // world = this camera
    tmpl_w.assign(tmpl.size(), 1.f);
    auto s = SkinHost(*graph, tmpl);
    if (!s.ok()) return s.status();
    tmpl_skin = std::move(s).value();
    for (std::size_t i = 0; i < pix.size(); ++i) pix[i].index = static_cast<std::int32_t>(i);
    out->new_points = std::move(pix);
    out->initialised_template = true;
    pose = Pose{};
    initialised = true;
    return Status::Ok();
  }

  // Adds template points where none lands, and nodes where the new points are not covered.
  Status GrowTemplate(const cv::Mat& depth, StereoSlamFrame* out) {
    const int cell = opt.templ.cell_px;
    cv::Mat occupied = cv::Mat::zeros((depth.rows + cell - 1) / cell, (depth.cols + cell - 1) / cell, CV_8UC1);
    const CameraIntrinsics& K = rig.left;
    // The cell each template point lands in (-1: none), in parallel; then marked serially.
    cell_of.resize(tmpl.size());
    ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<std::size_t>(0, tmpl.size(), 1024), [&](const auto& r) {
        for (std::size_t p = r.begin(); p < r.end(); ++p) {
          cell_of[p] = -1;
          const Eigen::Vector3d xw = tmpl[p].cast<double>() + Displacement(tmpl_skin, p, disp);
          const Eigen::Vector3d xc = pose.Apply(xw);
          if (xc.z() <= 0) continue;
          const Eigen::Vector2d uv = K.Project(xc);
          if (!K.Contains(uv.x(), uv.y())) continue;
          const int u = static_cast<int>(std::lround(uv.x())), v = static_cast<int>(std::lround(uv.y()));
          if (u < 0 || v < 0 || u >= depth.cols || v >= depth.rows) continue;
          cell_of[p] = (v / cell) * occupied.cols + u / cell;
        }
      });
    });
    std::uint8_t* occ = occupied.ptr<std::uint8_t>();
    for (const std::int32_t c : cell_of)
      if (c >= 0) occ[c] = 1;
    std::vector<Eigen::Vector3f> cam;
    std::vector<SlamNewPoint> pix;
    SamplePixels(depth, opt.templ.stride, &cam, &pix, &occupied, cell);
    if (cam.empty()) return Status::Ok();
    const SE3 Twc = pose.T_world_camera();
    std::vector<Eigen::Vector3f> world(cam.size());
    for (std::size_t i = 0; i < cam.size(); ++i) world[i] = (Twc * cam[i].cast<double>()).cast<float>();
    auto x0 = Canonicalise(world, disp, opt.refine.canonical_iterations, nullptr);
    if (!x0.ok()) return x0.status();
    const int before = graph->num_nodes();
    auto added = graph->AddNodesForUncoveredPoints(*x0);
    if (!added.ok()) return added.status();
    if (*added > 0) {
      // New nodes take the Gaussian-weighted displacement of the existing nodes near them.
      const auto& nodes = graph->nodes();
      const double sig = opt.graph.sigma(), reach = 3.0 * opt.graph.edge_reach();
      disp.resize(nodes.size());
      for (int i = before; i < static_cast<int>(nodes.size()); ++i) {
        Eigen::Vector3d acc = Eigen::Vector3d::Zero();
        double ws = 0;
        for (int j = 0; j < before; ++j) {
          const double d2 = (nodes[i] - nodes[j]).cast<double>().squaredNorm();
          if (d2 > reach * reach) continue;
          const double w = std::exp(-d2 / (2 * sig * sig)) + 1e-12;
          acc += w * Eigen::Vector3d(disp[j].x, disp[j].y, disp[j].z);
          ws += w;
        }
        if (ws > 0) acc /= ws;
        disp[i] = {static_cast<float>(acc.x()), static_cast<float>(acc.y()), static_cast<float>(acc.z())};
      }
      NRSLAM_RETURN_IF_ERROR(UploadDisplacements());
      out->nodes_added = *added;
    }
    const std::size_t first = tmpl.size();
    tmpl.insert(tmpl.end(), x0->begin(), x0->end());
    tmpl_w.resize(tmpl.size(), 1.f);
    for (std::size_t i = 0; i < pix.size(); ++i) pix[i].index = static_cast<std::int32_t>(first + i);
    out->new_points = std::move(pix);
    // Skinning of the whole template when nodes changed, else of the new points only.
    if (*added > 0 || tmpl_skin.num_nodes != static_cast<std::size_t>(graph->num_nodes())) {
      auto s = SkinHost(*graph, tmpl);
      if (!s.ok()) return s.status();
      tmpl_skin = std::move(s).value();
    } else {
      auto s = SkinHost(*graph, std::span<const Eigen::Vector3f>(tmpl).subspan(first));
      if (!s.ok()) return s.status();
      tmpl_skin.ids.insert(tmpl_skin.ids.end(), s->ids.begin(), s->ids.end());
      tmpl_skin.w.insert(tmpl_skin.w.end(), s->w.begin(), s->w.end());
    }
    return Status::Ok();
  }

  // Planar-TSDF fusion of the frame's depth into the template points in view
  // (SlamTemplateOptions::fuse_depth): returns how many points were merged. With `correction`,
  // also the correction of this frame's depth by the fused template, per cell
  // (SlamTemplateOptions::fused_reference_depth).
  int FuseDepth(const cv::Mat& depth_in, DepthCorrection* correction) {
    const cv::Mat depth = depth_in.isContinuous() ? depth_in : depth_in.clone();
    const CameraIntrinsics& K = rig.left;
    const int W = depth.cols, H = depth.rows;
    const float* D = depth.ptr<float>();
    const float trunc = static_cast<float>(opt.templ.fusion_truncation);
    const float cap = static_cast<float>(opt.templ.fusion_weight_cap);
    // ProcessDepth stores no depth as 0 and valid depth inside (min_depth, max_depth).
    const float dmin = std::max(static_cast<float>(opt.tracking.min_depth), 1e-6f);
    const float dmax = static_cast<float>(opt.tracking.max_depth);
    const Eigen::Matrix3d Rt = pose.R.transpose();
    int fused = 0;
    // Per merged point: its cell and the fused depth minus the frame's depth there.
    const int cs = opt.templ.cell_px, gw = (W + cs - 1) / cs, gh = (H + cs - 1) / cs;
    if (correction) {
      fuse_cell.assign(tmpl.size(), -1);
      fuse_residual.resize(tmpl.size());
    }
    ctx.impl().Run([&] {
      fused = tbb::parallel_reduce(
          tbb::blocked_range<std::size_t>(0, tmpl.size(), 1024), 0,
          [&](const tbb::blocked_range<std::size_t>& r, int acc) {
            for (std::size_t p = r.begin(); p < r.end(); ++p) {
              const Eigen::Vector3d xc = pose.Apply(tmpl[p].cast<double>() + Displacement(tmpl_skin, p, disp));
              if (!(xc.z() > dmin)) continue;
              const Eigen::Vector2d uv = K.Project(xc);
              if (!K.Contains(uv.x(), uv.y())) continue;
              const float Ds = kernels::SampleDepth(D, W, H, static_cast<float>(uv.x()), static_cast<float>(uv.y()),
                                                    dmin, dmax, trunc);
              if (!kernels::DepthValid(Ds, dmin, dmax)) continue;
              // Signed distance along the ray; beyond the band (a nearer surface hides the point, or
              // the depth belongs to another surface) nothing is merged.
              if (!(std::abs(Ds - xc.z()) < trunc)) continue;
              const float w = tmpl_w[p];
              const Eigen::Vector3d delta_c = xc * ((Ds / xc.z() - 1.0) / (w + 1.0));
              tmpl[p] += (Rt * delta_c).cast<float>();
              tmpl_w[p] = std::min(w + 1.f, cap);
              if (correction) {
                const int iu = std::clamp(static_cast<int>(std::lround(uv.x())), 0, W - 1);
                const int iv = std::clamp(static_cast<int>(std::lround(uv.y())), 0, H - 1);
                fuse_cell[p] = (iv / cs) * gw + iu / cs;
                fuse_residual[p] = static_cast<float>(xc.z() + delta_c.z() - Ds);
              }
              ++acc;
            }
            return acc;
          },
          [](int a, int b) { return a + b; });
    });
    if (correction) {
      DepthCorrection& c = *correction;
      c.cs = cs;
      c.gw = gw;
      c.gh = gh;
      c.mean.assign(static_cast<std::size_t>(gw) * gh, 0.f);
      c.has.assign(c.mean.size(), 0.f);
      std::vector<int> count(c.mean.size(), 0);
      for (std::size_t p = 0; p < tmpl.size(); ++p) {
        if (fuse_cell[p] < 0) continue;
        c.mean[fuse_cell[p]] += fuse_residual[p];
        ++count[fuse_cell[p]];
      }
      for (std::size_t i = 0; i < c.mean.size(); ++i)
        if (count[i] > 0) {
          c.mean[i] /= static_cast<float>(count[i]);
          c.has[i] = 1.f;
        }
    }
    return fused;
  }

  // Merges the frame into the mosaic through the current pose and deformation.
  Status IntegrateMosaic(const cv::Mat& colour_in, const cv::Mat& depth, StereoSlamFrame* out) {
    if (!opt.mosaic_enabled || colour_in.empty()) return Status::Ok();
    const auto t0 = Clock::now();
    if (!mosaic) {
      auto m = TemplateMap::Create(ctx, opt.mosaic);
      if (!m.ok()) return m.status();
      mosaic.emplace(std::move(m).value());
    }
    cv::Mat colour = colour_in;
    if (colour.type() == CV_8UC1) cv::cvtColor(colour_in, colour, cv::COLOR_GRAY2BGR);
    NRSLAM_RETURN_IF_ERROR(mosaic->Integrate(colour, depth, rig.left, pose.T_world_camera(), &*graph, &disp_dev));
    out->timings.push_back({"mosaic", MsSince(t0), ctx.backend()});
    return Status::Ok();
  }

  Expected<StereoSlamFrame> Track(const cv::Mat& grey, const cv::Mat& colour, const cv::Mat& depth,
                                  double valid_fraction, StereoSlamFrame out) {
    auto lost = [&](std::string why) {
      out.status = TrackingStatus::kLost;
      out.reason = std::move(why);
      out.T_world_camera = pose.T_world_camera();
      return out;
    };
    if (valid_fraction < opt.tracking.min_depth_fraction)
      return lost("depth missing: " + std::to_string(valid_fraction * 100) + " % of the pixels have depth");

    out.reference_index = ref.index;
    auto t0 = Clock::now();
    if (!frame_features) {
      auto cf = features.Detect(grey);
      if (!cf.ok()) return cf.status();
      frame_features = std::move(cf).value();
    }
    auto fm = features.Match(ref.features, *frame_features);
    if (!fm.ok()) return fm.status();
    const BackendKind feature_backend =
        frame_features->backend == BackendKind::kCuda && fm->backend == BackendKind::kCuda ? BackendKind::kCuda
                                                                                           : BackendKind::kCpu;
    out.timings.push_back({"features", MsSince(t0), feature_backend});
    t0 = Clock::now();
    auto lifted = LiftMatchesTo3D(*fm, ref.depth, depth, rig.left, rig.left, 1.0, opt.tracking.min_depth,
                                  opt.tracking.max_depth);
    if (!lifted.ok()) return lifted.status();
    if (!ref.correction.empty()) {
      // The reference end at the template-corrected depth of its pixel (the one the lift read).
      for (std::size_t i = 0; i < lifted->pa.size(); ++i) {
        const Eigen::Vector2d& x = fm->xa[lifted->match_index[i]];
        const double z = lifted->pa[i].z();
        const double zc = ref.correction.Corrected(z, static_cast<int>(std::lround(x.x())),
                                                   static_cast<int>(std::lround(x.y())), opt.tracking.min_depth,
                                                   opt.tracking.max_depth);
        if (zc != z) lifted->pa[i] *= zc / z;
      }
    }
    out.timings.push_back({"lift", MsSince(t0)});
    const std::size_t n = lifted->pa.size();
    out.matches.resize(n);
    for (std::size_t i = 0; i < n; ++i) {
      SlamMatch& m = out.matches[i];
      const int mi = lifted->match_index[i];
      m.uv_ref = fm->xa[mi];
      m.uv = fm->xb[mi];
      m.p_ref = lifted->pa[i];
      m.p = lifted->pb[i];
      m.inlier = !opt.emdq_tracking;
    }
    if (static_cast<int>(n) < opt.tracking.min_matches)
      return lost("too few matches: " + std::to_string(n) + " with depth (minimum " +
                  std::to_string(opt.tracking.min_matches) + ")");

    // An error inside an earlier commit (in template growth, after nodes were added) can leave the
    // reference's displacements shorter than the graph: complete them with the current ones.
    for (std::size_t i = ref.disp.size(); i < disp.size(); ++i) ref.disp.push_back(disp[i]);
    Pose next = ref.pose;
    // Untracked nodes keep their current displacement; tracked ones are updated from the reference's
    // (the same vector unless the reference is a relocalisation keyframe).
    std::vector<Float3> d_next = disp;
    bool degraded = false;
    std::string degraded_why;
    const auto& nodes = graph->nodes();
    const int num_nodes = static_cast<int>(nodes.size());

    if (opt.emdq_tracking) {
      t0 = Clock::now();
      auto er = emdq.Compute3D(lifted->pb, lifted->pa);  // field maps frame-t points to frame t+1
      out.timings.push_back({"emdq", MsSince(t0), er.ok() ? er->backend : BackendKind::kCpu});
      if (!er.ok()) {
        if (er.status().code() == StatusCode::kNotConverged || er.status().code() == StatusCode::kInvalidArgument)
          return lost("EMDQ found no consistent motion: " + er.status().message());
        return er.status();
      }
      for (std::size_t i = 0; i < n; ++i) {
        out.matches[i].inlier = er->inlier[i] != 0;
        out.matches[i].error = er->error2_normalised[i];
      }
      out.num_inliers = er->num_inliers;
      const double ratio = static_cast<double>(er->num_inliers) / static_cast<double>(n);
      if (ratio < opt.tracking.min_inlier_ratio)
        return lost("low EMDQ inlier ratio " + std::to_string(ratio) + " (minimum " +
                    std::to_string(opt.tracking.min_inlier_ratio) + ")");
      if (ratio < opt.tracking.degraded_inlier_ratio) {
        degraded = true;
        degraded_why = "EMDQ inlier ratio " + std::to_string(ratio) + " below " +
                       std::to_string(opt.tracking.degraded_inlier_ratio);
      }

      t0 = Clock::now();
      // The field is evaluated at the nodes in the reference view only (the others are not tracked).
      std::vector<Eigen::Vector3d> xc;
      std::vector<int> in_view;
      for (int i = 0; i < num_nodes; ++i) {
        Eigen::Vector3d x;
        if (!NodeInView(ref.pose, ref.disp[i], i, &x)) continue;
        xc.push_back(x);
        in_view.push_back(i);
      }
      auto field = emdq.EvaluateField(xc);
      if (!field.ok()) return field.status();
      const double gate = opt.tracking.uncertainty_gate * er->threshold * er->threshold;
      std::vector<int> tracked;
      std::vector<Eigen::Vector3d> a, b, fit_src;
      for (std::size_t j = 0; j < in_view.size(); ++j) {
        const int i = in_view[j];
        if (!((*field)[j].uncertainty <= gate) || !(*field)[j].x_mapped.allFinite()) continue;
        tracked.push_back(i);
        a.push_back(xc[j]);
        b.push_back((*field)[j].x_mapped);
        fit_src.push_back(opt.tracking.anchored_split ? ref.pose.Apply(nodes[i].cast<double>()) : xc[j]);
      }
      if (static_cast<int>(tracked.size()) < opt.tracking.min_tracked_nodes)
        return lost("no nodes in view: " + std::to_string(tracked.size()) + " nodes inside the EMDQ field (minimum " +
                    std::to_string(opt.tracking.min_tracked_nodes) + ")");
      auto fit = slam::FitRigid(fit_src, b);
      if (!fit.ok()) return lost("rigid fit failed: " + fit.status().message());
      if (opt.tracking.rigid_fit_robust_scale > 0) {
        std::vector<double> w(a.size());
        const double c = opt.tracking.rigid_fit_robust_scale;
        for (int pass = 0; pass < 5 && fit.ok(); ++pass) {
          int kept = 0;
          for (std::size_t j = 0; j < a.size(); ++j) {
            const double e = (fit->R * fit_src[j] + fit->t - b[j]).norm() / c;
            w[j] = e < 1 ? (1 - e * e) * (1 - e * e) : 0.0;
            kept += w[j] > 0;
          }
          if (kept < opt.tracking.min_tracked_nodes) break;  // keep the last fit
          auto refit = slam::FitRigid(fit_src, b, w);
          if (!refit.ok()) break;
          fit = std::move(refit);
        }
      }
      const slam::WorldToCamera up = slam::UpdatePose({ref.pose.R, ref.pose.t}, fit->R, fit->t);
      next.R = up.R;
      next.t = up.t;
      // Orthonormalise against round-off accumulated over frames.
      next.R = Eigen::Quaterniond(next.R).normalized().toRotationMatrix();
      for (std::size_t j = 0; j < tracked.size(); ++j) {
        const Float3 base = ref.disp[tracked[j]];
        const Eigen::Vector3d dn = slam::UpdateDisplacement(Eigen::Vector3d(base.x, base.y, base.z), a[j], b[j],
                                                            fit->R, fit->t, {next.R, next.t});
        d_next[tracked[j]] = {static_cast<float>(dn.x()), static_cast<float>(dn.y()), static_cast<float>(dn.z())};
      }
      out.timings.push_back({"tracking", MsSince(t0)});
    }

    // Plausibility of the tracked step.
    {
      const Eigen::Matrix3d dR = next.R * ref.pose.R.transpose();
      const Eigen::Vector3d dt = next.T_world_camera().translation() - ref.pose.T_world_camera().translation();
      if (dt.norm() > opt.tracking.max_translation_step || RotationAngleDeg(dR) > opt.tracking.max_rotation_step_deg)
        return lost("implausible motion: " + std::to_string(dt.norm() * 1000) + " mm, " +
                    std::to_string(RotationAngleDeg(dR)) + " deg from the reference frame");
    }

    if (opt.refinement) {
      t0 = Clock::now();
      auto st = Refine(out.matches, next, &d_next, &out.refine);
      if (!st.ok()) return st;
      if (out.refine.ran && !out.refine.accepted) {
        degraded = true;
        if (!degraded_why.empty()) degraded_why += "; ";
        degraded_why += "refinement rejected";
      }
      out.timings.push_back({"refine", MsSince(t0), refine_backend});
      if (!opt.emdq_tracking && !out.refine.accepted)
        return lost("refinement diverged and no EMDQ tracking to fall back on");
    }

    // Commit.
    pose = next;
    disp = std::move(d_next);
    NRSLAM_RETURN_IF_ERROR(UploadDisplacements());
    ref.pose = pose;
    ref.disp = disp;
    ref.depth = depth;
    ref.features = std::move(*frame_features);
    frame_features.reset();
    ref.index = out.index;
    if (opt.templ.fuse_depth) {
      t0 = Clock::now();
      ref.correction = {};
      out.points_fused = FuseDepth(depth, opt.templ.fused_reference_depth ? &ref.correction : nullptr);
      out.timings.push_back({"fusion", MsSince(t0)});
    }
    t0 = Clock::now();
    NRSLAM_RETURN_IF_ERROR(GrowTemplate(depth, &out));
    ref.disp = disp;
    out.timings.push_back({"template", MsSince(t0)});
    NRSLAM_RETURN_IF_ERROR(IntegrateMosaic(colour, depth, &out));
    out.status = degraded ? TrackingStatus::kDegraded : TrackingStatus::kOk;
    out.reason = degraded_why;
    out.T_world_camera = pose.T_world_camera();
    return out;
  }

  // After a frame tracked with status ok (or the first frame): stores the reference it became as a
  // keyframe when its camera moved far enough from the newest keyframe's.
  void MaybeAddKeyframe() {
    const int cap = opt.tracking.relocalisation_keyframes;
    if (cap <= 0 || ref.index < 0) return;
    if (!keyframes.empty()) {
      const Reference& last = keyframes.back();
      const Eigen::Vector3d dc = ref.pose.T_world_camera().translation() - last.pose.T_world_camera().translation();
      const double rot = RotationAngleDeg(ref.pose.R * last.pose.R.transpose());
      if (dc.norm() < opt.tracking.keyframe_min_translation && rot < opt.tracking.keyframe_min_rotation_deg) return;
    }
    // The depth is copied: StereoSlamFrame::depth hands the frame's map to the caller.
    keyframes.push_back(ref);
    keyframes.back().depth = ref.depth.clone();
    while (static_cast<int>(keyframes.size()) > cap) keyframes.pop_front();
  }

  // The displacements a keyframe is tracked from: the keyframe's own for the nodes that were in its
  // view (their positions at that time anchor the EMDQ field), the current ones for the others
  // (nodes seen since, or added after it).
  std::vector<Float3> KeyframeDisplacements(const Reference& kf) const {
    std::vector<Float3> d = disp;
    const std::size_t n = std::min(kf.disp.size(), d.size());
    Eigen::Vector3d x;
    for (std::size_t i = 0; i < n; ++i)
      if (NodeInView(kf.pose, kf.disp[i], static_cast<int>(i), &x)) d[i] = kf.disp[i];
    return d;
  }

  // Whether node i, displaced by d, is in front of the camera at `pose` and inside its image; *x:
  // its camera-frame position.
  bool NodeInView(const Pose& pose, const Float3& d, int i, Eigen::Vector3d* x) const {
    *x = pose.Apply(graph->nodes()[i].cast<double>() + Eigen::Vector3d(d.x, d.y, d.z));
    if (x->z() <= 0) return false;
    const Eigen::Vector2d uv = rig.left.Project(*x);
    return rig.left.Contains(uv.x(), uv.y());
  }

  // A frame that the last tracked frame could not place (`lost`, features detected): tracking is
  // tried against the keyframes that share the most matches with it. Returns the first placed
  // result (relocalised), or `lost` with the attempts added to its reason.
  Expected<StereoSlamFrame> Relocalise(const cv::Mat& grey, const cv::Mat& colour, const cv::Mat& depth,
                                       double valid_fraction, const StereoSlamFrame& base, StereoSlamFrame lost,
                                       Clock::time_point first_attempt) {
    const auto t0 = Clock::now();
    // Ranking by a probe: every kProbeStride-th feature of this frame (host descriptors), matched
    // against each keyframe's features (ratio test and mutual check as usual); a keyframe is a
    // candidate when the probe's matches, scaled back by the stride, reach min_matches. Tracking
    // against a candidate then matches all features.
    constexpr int kProbeStride = 4;
    FeatureSet probe;
    const FeatureSet& cur = *frame_features;
    if (!cur.descriptors.empty()) {
      for (int i = 0; i < static_cast<int>(cur.keypoints.size()); i += kProbeStride) {
        probe.keypoints.push_back(cur.keypoints[i]);
        probe.descriptors.push_back(cur.descriptors.row(i));
      }
    }
    std::vector<std::pair<std::size_t, int>> ranked;  // (probe matches, keyframe slot)
    for (int k = static_cast<int>(keyframes.size()) - 1; k >= 0; --k) {
      if (keyframes[k].index == ref.index) continue;
      auto fm = features.Match(keyframes[k].features, probe);
      if (!fm.ok()) return fm.status();
      if (static_cast<int>(fm->xa.size()) * kProbeStride >= opt.tracking.min_matches) ranked.push_back({fm->xa.size(), k});
    }
    // Most matches first; among equals the newer keyframe (the loop went newest first).
    std::stable_sort(ranked.begin(), ranked.end(), [](const auto& a, const auto& b) { return a.first > b.first; });
    if (static_cast<int>(ranked.size()) > opt.tracking.relocalisation_candidates)
      ranked.resize(opt.tracking.relocalisation_candidates);
    std::string why;
    int tried = 0;
    for (const auto& [count, k] : ranked) {
      Reference saved = std::move(ref);
      const Reference& kf = keyframes[k];
      ref = {kf.index, kf.features, kf.depth, kf.correction, kf.pose, KeyframeDisplacements(kf)};
      ++tried;
      // Stage "relocalise" of a placed frame: everything before the attempt that placed it (the
      // attempt against the last tracked frame with the detection, the ranking, failed attempts).
      const double before_ms = MsSince(first_attempt);
      auto r = Track(grey, colour, depth, valid_fraction, base);
      if (r.ok() && r->status != TrackingStatus::kLost) {
        // Placed: the frame committed itself as the new reference (Track); `saved` is dropped.
        r->relocalised = true;
        r->keyframes_tried = tried;
        r->timings.insert(r->timings.begin(), SlamStageTime{"relocalise", before_ms});
        return r;
      }
      // Track commits only a placed frame (and then consumes frame_features); an error after its
      // commit leaves the new reference in place, as on the normal path.
      if (frame_features) ref = std::move(saved);
      if (!r.ok()) return r.status();
      why += (why.empty() ? "" : "; ") + std::string("keyframe ") + std::to_string(kf.index) + ": " + r->reason;
    }
    lost.keyframes_tried = tried;
    if (tried > 0) lost.reason += "; relocalisation failed against " + std::to_string(tried) + " keyframe(s) (" + why + ")";
    else if (keyframes.size() > 1 || (keyframes.size() == 1 && keyframes[0].index != ref.index))
      lost.reason += "; no keyframe shares about " + std::to_string(opt.tracking.min_matches) + " matches with it";
    lost.timings.push_back({"relocalise", MsSince(t0)});
    return lost;
  }

  Status Refine(std::vector<SlamMatch>& matches, Pose& next, std::vector<Float3>* d_next, SlamRefineSummary* rs) {
    const auto t_prepare = Clock::now();
    // Canonical positions of the matches from the reference frame (held fixed).
    std::vector<Eigen::Vector3f> world;
    std::vector<int> which;
    const SE3 Twc_ref = ref.pose.T_world_camera();
    for (std::size_t i = 0; i < matches.size(); ++i) {
      if (!matches[i].inlier) continue;
      world.push_back((Twc_ref * matches[i].p_ref).cast<float>());
      which.push_back(static_cast<int>(i));
    }
    if (world.size() < 3) return Status::Ok();
    HostSkinning skin;
    auto c = Canonicalise(world, ref.disp, opt.refine.canonical_iterations, &skin);
    if (!c.ok()) return c.status();
    slam::RefineProblem p;
    p.num_nodes = graph->num_nodes();
    p.lambda = opt.refine.arap_weight;
    p.prior = opt.refine.prior_weight * opt.refine.arap_weight;
    p.huber_delta = opt.refine.huber_delta;
    p.displacement_init = *d_next;
    const int k = std::min(skin.k, slam::kMaxEdgeNodes);
    for (std::size_t j = 0; j < which.size(); ++j) {
      const SlamMatch& m = matches[which[j]];
      slam::MatchEdge e;
      bool any = false;
      for (int s = 0; s < k; ++s) {
        e.node[s] = skin.ids[j * skin.k + s];
        e.w[s] = e.node[s] >= 0 ? skin.w[j * skin.k + s] : 0.f;
        any = any || (e.node[s] >= 0 && e.w[s] > 0);
        if (e.node[s] >= 0 && !(e.w[s] > 0)) e.node[s] = -1;
      }
      if (!any) continue;
      for (int i = 0; i < 3; ++i) {
        e.p[i] = static_cast<float>(m.p[i]);
        e.c[i] = (*c)[j][i];
      }
      e.weight = static_cast<float>(1.0 / (m.error + 1.0));
      p.matches.push_back(e);
    }
    for (const GraphEdge& g : graph->edges()) p.arap.push_back({g.a, g.b, g.weight});
    if (p.matches.size() < 3) return Status::Ok();
    slam::RefineState s;
    for (int r = 0; r < 3; ++r) {
      for (int cc = 0; cc < 3; ++cc) s.R[r * 3 + cc] = next.R(r, cc);
      s.t[r] = next.t(r);
    }
    s.d = *d_next;
    rs->ran = true;
    rs->match_edges = static_cast<int>(p.matches.size());
    rs->arap_edges = static_cast<int>(p.arap.size());
    const auto t_solve = Clock::now();
    rs->prepare_ms = std::chrono::duration<double, std::milli>(t_solve - t_prepare).count();
    auto sum = solver.Solve(p, &s);
    rs->solve_ms = MsSince(t_solve);
    if (!sum.ok()) return sum.status();
    rs->solver = sum->solver;
    refine_backend = sum->backend;
    rs->initial_cost = sum->initial_cost;
    rs->final_cost = sum->final_cost;
    rs->iterations = sum->iterations;
    Pose refined;
    refined.R = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(s.R);
    refined.t = Eigen::Vector3d(s.t[0], s.t[1], s.t[2]);
    const double dpos = (refined.T_world_camera().translation() - next.T_world_camera().translation()).norm();
    const double drot = RotationAngleDeg(refined.R * next.R.transpose());
    bool finite = refined.R.allFinite() && refined.t.allFinite();
    for (const Float3& d : s.d) finite = finite && std::isfinite(d.x) && std::isfinite(d.y) && std::isfinite(d.z);
    rs->accepted = sum->usable && finite && sum->final_cost <= sum->initial_cost * (1 + 1e-6) &&
                   dpos <= opt.refine.max_pose_change && drot <= opt.refine.max_rotation_change_deg;
    if (rs->accepted) {
      next = refined;
      *d_next = std::move(s.d);
    }
    return Status::Ok();
  }
};

StereoSlam::StereoSlam(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
StereoSlam::StereoSlam(StereoSlam&&) noexcept = default;
StereoSlam& StereoSlam::operator=(StereoSlam&&) noexcept = default;
StereoSlam::~StereoSlam() = default;

Expected<StereoSlam> StereoSlam::Create(const Context& ctx, const StereoRig& rig, const StereoSlamOptions& options) {
  NRSLAM_RETURN_IF_ERROR(rig.Validate());
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  auto fm = FeatureMatcher::Create(ctx, options.features);
  if (!fm.ok()) return fm.status();
  auto em = Emdq::Create(ctx, options.emdq);
  if (!em.ok()) return em.status();
  slam::SlamSolverOptions so;
  so.solver = ResolveRefineSolver(options.refine.solver, ctx);
  so.max_iterations = options.refine.max_iterations;
  so.max_time_ms = options.refine.max_time_ms;
  so.threads = options.refine.threads > 0 ? options.refine.threads : ctx.num_threads();
  auto solver = slam::SlamSolver::Create(ctx, so);
  if (!solver.ok()) return solver.status();
  auto impl = std::make_unique<Impl>(ctx, rig, options, std::move(fm).value(), std::move(em).value(),
                                     std::move(solver).value());
  return StereoSlam(std::move(impl));
}

Expected<StereoSlamFrame> StereoSlam::Process(const cv::Mat& left, const cv::Mat& right, double timestamp) {
  Impl& im = *impl_;
  const int W = im.rig.left.width, H = im.rig.left.height;
  for (const auto& [img, name] : {std::pair{&left, "left"}, std::pair{&right, "right"}}) {
    if (img->empty()) return InvalidArgument(std::string("StereoSlam::Process: the ") + name + " image is empty");
    if (img->cols != W || img->rows != H)
      return InvalidArgument(std::string("StereoSlam::Process: the ") + name + " image is " + std::to_string(img->cols) +
                             " x " + std::to_string(img->rows) + ", the rig is " + std::to_string(W) + " x " +
                             std::to_string(H));
    if (img->type() != CV_8UC3 && img->type() != CV_8UC1)
      return InvalidArgument(std::string("StereoSlam::Process: the ") + name + " image must be CV_8UC3 or CV_8UC1");
  }
  if (!std::isfinite(timestamp)) return InvalidArgument("StereoSlam::Process: non-finite timestamp");
  const auto t0 = Clock::now();
  if (!im.stereo) {
    auto sm = StereoMatcher::Create(im.ctx, im.opt.stereo);
    if (!sm.ok()) return sm.status();
    im.stereo.emplace(std::move(sm).value());
  }
  auto sr = im.stereo->Compute(left, right);
  if (!sr.ok()) return sr.status();
  auto depth = DisparityToDepth(im.ctx, *sr, im.rig);
  if (!depth.ok()) return depth.status();
  const double stereo_ms = MsSince(t0);
  auto out = ProcessDepth(left, *depth, timestamp);
  if (!out.ok()) return out;
  out->timings.insert(out->timings.begin(), SlamStageTime{"stereo", stereo_ms, sr->backend});
  out->total_ms += stereo_ms;
  if (sr->backend != BackendKind::kCuda) out->backend = BackendKind::kCpu;
  return out;
}

Expected<StereoSlamFrame> StereoSlam::ProcessDepth(const cv::Mat& left, const cv::Mat& depth_in, double timestamp) {
  Impl& im = *impl_;
  const int W = im.rig.left.width, H = im.rig.left.height;
  if (left.empty()) return InvalidArgument("StereoSlam::ProcessDepth: the left image is empty");
  if (left.type() != CV_8UC3 && left.type() != CV_8UC1)
    return InvalidArgument("StereoSlam::ProcessDepth: the left image must be CV_8UC3 or CV_8UC1");
  if (depth_in.empty()) return InvalidArgument("StereoSlam::ProcessDepth: the depth map is empty");
  if (depth_in.type() != CV_32FC1) return InvalidArgument("StereoSlam::ProcessDepth: the depth map must be CV_32FC1 metres");
  if (left.cols != W || left.rows != H || depth_in.cols != W || depth_in.rows != H)
    return InvalidArgument("StereoSlam::ProcessDepth: image " + std::to_string(left.cols) + " x " +
                           std::to_string(left.rows) + " / depth " + std::to_string(depth_in.cols) + " x " +
                           std::to_string(depth_in.rows) + " do not match the rig's " + std::to_string(W) + " x " +
                           std::to_string(H));
  if (!std::isfinite(timestamp)) return InvalidArgument("StereoSlam::ProcessDepth: non-finite timestamp");

  StereoSlamFrame out;
  out.index = im.frames++;
  out.timestamp = timestamp;
  out.backend = im.ctx.backend();
  // Depth outside the range, NaN or inf is no depth.
  cv::Mat depth(H, W, CV_32FC1);
  const double zmin = im.opt.tracking.min_depth, zmax = im.opt.tracking.max_depth;
  long valid = 0;
  im.ctx.impl().Run([&] {
    valid = tbb::parallel_reduce(
        tbb::blocked_range<int>(0, H, 16), 0L,
        [&](const tbb::blocked_range<int>& r, long acc) {
          for (int v = r.begin(); v < r.end(); ++v) {
            const float* s = depth_in.ptr<float>(v);
            float* d = depth.ptr<float>(v);
            for (int u = 0; u < W; ++u) {
              const float z = s[u];
              const bool ok = std::isfinite(z) && z > zmin && z < zmax;
              d[u] = ok ? z : 0.f;
              acc += ok;
            }
          }
          return acc;
        },
        [](long a, long b) { return a + b; });
  });
  const double valid_fraction = static_cast<double>(valid) / (static_cast<double>(W) * H);
  cv::Mat grey;
  if (left.type() == CV_8UC3)
    cv::cvtColor(left, grey, cv::COLOR_BGR2GRAY);
  else
    grey = left;  // only read (feature detection)

  Expected<StereoSlamFrame> result = Status::Ok();
  if (!im.initialised) {
    if (valid_fraction < im.opt.tracking.min_depth_fraction) {
      out.status = TrackingStatus::kLost;
      out.reason = "depth missing: " + std::to_string(valid_fraction * 100) + " % of the pixels have depth; template not initialised";
      result = std::move(out);
    } else {
      const auto t0 = Clock::now();
      Status s = im.Initialise(depth, &out);
      if (!s.ok()) {
        if (s.code() != StatusCode::kInvalidArgument) return s;
        out.status = TrackingStatus::kLost;
        out.reason = "template not initialised: " + s.message();
      } else {
        out.status = TrackingStatus::kOk;
        auto fs = im.features.Detect(grey);
        if (!fs.ok()) return fs.status();
        im.ref.features = std::move(fs).value();
        im.ref.depth = depth;
        im.ref.correction = {};
        im.ref.pose = im.pose;
        im.ref.disp = im.disp;
        im.ref.index = out.index;
        im.keyframes.clear();
        im.MaybeAddKeyframe();
      }
      out.timings.push_back({"template", MsSince(t0)});
      if (im.initialised) NRSLAM_RETURN_IF_ERROR(im.IntegrateMosaic(left, depth, &out));
      out.T_world_camera = im.pose.T_world_camera();
      result = std::move(out);
    }
  } else {
    im.frame_features.reset();
    const StereoSlamFrame base = out;
    const auto first_attempt = Clock::now();
    result = im.Track(grey, left, depth, valid_fraction, std::move(out));
    // Features were detected (the frame has depth) but the last tracked frame could not place it.
    if (result.ok() && result->status == TrackingStatus::kLost && im.frame_features && !im.keyframes.empty())
      result = im.Relocalise(grey, left, depth, valid_fraction, base, std::move(result).value(), first_attempt);
    im.frame_features.reset();
    if (result.ok() && result->status == TrackingStatus::kOk) im.MaybeAddKeyframe();
  }
  if (!result.ok()) return result;
  StereoSlamFrame& f = *result;
  f.depth = depth;
  f.num_nodes = im.graph ? im.graph->num_nodes() : 0;
  f.node_displacements.resize(im.disp.size());
  for (std::size_t i = 0; i < im.disp.size(); ++i)
    f.node_displacements[i] = Eigen::Vector3f(im.disp[i].x, im.disp[i].y, im.disp[i].z);
  f.total_ms = 0;
  for (const auto& t : f.timings) f.total_ms += t.ms;
  // Feature detection and matching run on the host (OpenCV), so a frame is a CPU frame even when
  // the stereo, EMDQ or refinement stages ran on the device (SlamStageTime::backend says which).
  f.backend = BackendKind::kCpu;
  return result;
}

const StereoSlamOptions& StereoSlam::options() const { return impl_->opt; }
const StereoRig& StereoSlam::rig() const { return impl_->rig; }
const Context& StereoSlam::context() const { return impl_->ctx; }
bool StereoSlam::initialised() const { return impl_->initialised; }
const DeformationGraph& StereoSlam::graph() const {
  if (!impl_->graph) throw Error(FailedPrecondition("StereoSlam::graph: not initialised"));
  return *impl_->graph;
}
const Buffer<Float3>& StereoSlam::node_displacements() const { return impl_->disp_dev; }
const std::vector<Eigen::Vector3f>& StereoSlam::template_points() const { return impl_->tmpl; }
const std::vector<float>& StereoSlam::template_weights() const { return impl_->tmpl_w; }
std::vector<int> StereoSlam::keyframe_indices() const {
  std::vector<int> out;
  for (const auto& k : impl_->keyframes) out.push_back(k.index);
  return out;
}
cv::Mat StereoSlam::reference_depth() const {
  const Impl& im = *impl_;
  if (im.ref.depth.empty() || im.ref.correction.empty()) return im.ref.depth.clone();
  cv::Mat out = im.ref.depth.clone();
  const double zmin = im.opt.tracking.min_depth, zmax = im.opt.tracking.max_depth;
  for (int v = 0; v < out.rows; ++v) {
    float* d = out.ptr<float>(v);
    for (int u = 0; u < out.cols; ++u) {
      if (d[u] > 0) d[u] = static_cast<float>(im.ref.correction.Corrected(d[u], u, v, zmin, zmax));
    }
  }
  return out;
}
Expected<std::vector<Eigen::Vector3f>> StereoSlam::DeformPoints(std::span<const Eigen::Vector3f> canonical) const {
  const Impl& im = *impl_;
  std::vector<Eigen::Vector3f> out(canonical.begin(), canonical.end());
  if (!im.graph || canonical.empty()) return out;
  auto skin = SkinHost(*im.graph, canonical);
  if (!skin.ok()) return skin.status();
  for (std::size_t p = 0; p < out.size(); ++p) out[p] += Displacement(*skin, p, im.disp).cast<float>();
  return out;
}

const TemplateMap* StereoSlam::mosaic() const { return impl_->mosaic ? &*impl_->mosaic : nullptr; }

Expected<std::vector<Eigen::Vector3f>> StereoSlam::DeformedTemplatePoints() const {
  const Impl& im = *impl_;
  std::vector<Eigen::Vector3f> out(im.tmpl.size());
  for (std::size_t p = 0; p < im.tmpl.size(); ++p)
    out[p] = im.tmpl[p] + Displacement(im.tmpl_skin, p, im.disp).cast<float>();
  return out;
}

}  // namespace nrslam
