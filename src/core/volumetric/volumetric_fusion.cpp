// VolumetricFusion: the per-frame pipeline over the existing volumetric pieces (see the header).
#include "nrslam/volumetric/volumetric_fusion.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <limits>
#include <optional>
#include <sstream>
#include <unordered_map>

#include "core/validate.hpp"
#include "nrslam/core/eigen_conversions.hpp"

namespace nrslam {

namespace {

using Clock = std::chrono::steady_clock;
double MsSince(Clock::time_point t0) { return std::chrono::duration<double, std::milli>(Clock::now() - t0).count(); }

constexpr const char* kOwner = "VolumetricFusionOptions";

Status Prefix(const Status& s, const std::string& what) {
  if (s.ok()) return s;
  return Status(s.code(), what + ": " + s.message());
}

bool SameIntrinsics(const CameraIntrinsics& a, const CameraIntrinsics& b) {
  auto eq = [](double x, double y) { return std::abs(x - y) <= 1e-6 * std::max(1.0, std::abs(x)); };
  return a.width == b.width && a.height == b.height && eq(a.fx, b.fx) && eq(a.fy, b.fy) && eq(a.cx, b.cx) &&
         eq(a.cy, b.cy);
}

}  // namespace

std::string_view ToString(FusionInputError e) {
  switch (e) {
    case FusionInputError::kNone: return "none";
    case FusionInputError::kEmptyDepth: return "empty_depth";
    case FusionInputError::kDepthType: return "depth_type";
    case FusionInputError::kColorType: return "color_type";
    case FusionInputError::kThermalType: return "thermal_type";
    case FusionInputError::kSizeMismatch: return "size_mismatch";
    case FusionInputError::kIntrinsicsMismatch: return "intrinsics_mismatch";
    case FusionInputError::kNoValidDepth: return "no_valid_depth";
    case FusionInputError::kBadTimestamp: return "bad_timestamp";
  }
  return "unknown";
}

// ---- options -------------------------------------------------------------------------------

VolumetricFusionOptions VolumetricFusionOptions::Default() { return ForVoxelSize(0.0015); }

VolumetricFusionOptions VolumetricFusionOptions::ForVoxelSize(double voxel) {
  VolumetricFusionOptions o;
  o.voxel_size = voxel;
  o.icp.max_distance = std::max(0.01, 6 * voxel);
  o.association.max_distance = std::max(0.01, 6 * voxel);
  o.association.max_depth_jump = std::max(0.01, 6 * voxel);
  o.bounds_margin = std::max(0.02, 12 * voxel);
  return o;
}

VolumetricFusionOptions VolumetricFusionOptions::Fast() {
  VolumetricFusionOptions o = Default();
  o.solver.method = NonRigidMethod::kGaussNewtonPcg;
  o.max_samples = 30000;
  o.keyframes.max_keyframes = 3;
  return o;
}

VolumetricFusionOptions VolumetricFusionOptions::Rigid(const VolumetricFusionOptions& base) {
  VolumetricFusionOptions o = base;
  o.nonrigid = false;
  return o;
}

Status VolumetricFusionOptions::Validate() const {
  NRSLAM_OPTION_FINITE(kOwner, voxel_size);
  NRSLAM_OPTION_GT(kOwner, voxel_size, 0);
  NRSLAM_OPTION_FINITE(kOwner, truncation_voxels);
  NRSLAM_OPTION_GE(kOwner, truncation_voxels, 1);
  NRSLAM_OPTION_FINITE(kOwner, max_weight);
  NRSLAM_OPTION_GT(kOwner, max_weight, 0);
  NRSLAM_OPTION_FINITE(kOwner, channel_max_weight);
  NRSLAM_OPTION_GT(kOwner, channel_max_weight, 0);
  NRSLAM_OPTION_FINITE(kOwner, bounds_margin);
  NRSLAM_OPTION_GE(kOwner, bounds_margin, 0);
  if (!auto_bounds) {
    if (!bounds_min.allFinite() || !bounds_max.allFinite() || !(bounds_max.array() > bounds_min.array()).all())
      return InvalidArgument(std::string(kOwner) + ".bounds_min/bounds_max: must be finite with max > min on every axis");
  }
  NRSLAM_OPTION_FINITE(kOwner, min_depth);
  NRSLAM_OPTION_GE(kOwner, min_depth, 0);
  NRSLAM_OPTION_FINITE(kOwner, max_depth);
  NRSLAM_CHECK_OPTION(kOwner, max_depth, max_depth > min_depth, "> min_depth");
  NRSLAM_OPTION_GE(kOwner, max_voxels, 8);
  NRSLAM_OPTION_FINITE(kOwner, mesh_min_weight);
  NRSLAM_OPTION_GT(kOwner, mesh_min_weight, 0);
  NRSLAM_OPTION_FINITE(kOwner, node_spacing_voxels);
  NRSLAM_OPTION_GT(kOwner, node_spacing_voxels, 0);
  NRSLAM_OPTION_FINITE(kOwner, insertion_distance_voxels);
  NRSLAM_OPTION_GE(kOwner, insertion_distance_voxels, 0);
  NRSLAM_OPTION_GE(kOwner, max_samples, 100);
  NRSLAM_OPTION_GE(kOwner, keyframe_interval, 1);
  NRSLAM_OPTION_GE(kOwner, rounds, 1);
  NRSLAM_OPTION_GE(kOwner, min_optimisation_steps, 0);
  NRSLAM_RETURN_IF_ERROR(Prefix(icp.Validate(), std::string(kOwner) + ".icp"));
  NRSLAM_RETURN_IF_ERROR(Prefix(association.Validate(), std::string(kOwner) + ".association"));
  NRSLAM_RETURN_IF_ERROR(Prefix(keyframes.Validate(), std::string(kOwner) + ".keyframes"));
  NRSLAM_RETURN_IF_ERROR(Prefix(solver.Validate(), std::string(kOwner) + ".solver"));
  if (temperature) NRSLAM_RETURN_IF_ERROR(Prefix(pouring.Validate(), std::string(kOwner) + ".pouring"));
  return Status();
}

Status SurfaceComparisonOptions::Validate() const {
  constexpr const char* o = "SurfaceComparisonOptions";
  NRSLAM_OPTION_FINITE(o, max_distance);
  NRSLAM_OPTION_GT(o, max_distance, 0);
  NRSLAM_OPTION_FINITE(o, sample_spacing);
  NRSLAM_OPTION_GT(o, sample_spacing, 0);
  NRSLAM_OPTION_FINITE(o, completeness_tolerance);
  NRSLAM_OPTION_GT(o, completeness_tolerance, 0);
  return Status();
}

// ---- the pipeline --------------------------------------------------------------------------

struct VolumetricFusion::Impl {
  Context ctx;
  CameraIntrinsics K;
  VolumetricFusionOptions opt;
  SE3 T_world_camera0;
  double pouring_c = 0;
  int frames = 0;
  bool initialised = false;

  std::optional<TsdfVolume> volume;
  std::optional<GridDeformationField> field;
  std::optional<ProjectiveIcp> icp;
  std::optional<DenseAssociation> assoc;
  std::optional<NonRigidSolver> solver;
  std::optional<KeyframeAnchors> keyframes;

  // The model after the last frame: canonical mesh vertices / normals (subsampled samples on the
  // backend, all vertices on the host for insertion).
  std::vector<Eigen::Vector3f> sample_points, sample_normals;
  Buffer<Float3> X, N, W, WN;
  Buffer<DenseMatch> M;
  Buffer<float> depth_buf;
  std::size_t mesh_vertices = 0;

  cv::Mat CleanDepth(const cv::Mat& d) const {
    cv::Mat out = d.clone();
    const float lo = static_cast<float>(opt.min_depth), hi = static_cast<float>(opt.max_depth);
    for (int v = 0; v < out.rows; ++v) {
      float* row = out.ptr<float>(v);
      for (int u = 0; u < out.cols; ++u)
        if (!std::isfinite(row[u]) || row[u] < lo || row[u] > hi) row[u] = 0.f;
    }
    return out;
  }

  Status CreateModel(const cv::Mat& depth) {
    Eigen::Vector3d lo, hi;
    if (opt.auto_bounds) {
      std::vector<float> xs[3];
      for (int v = 0; v < depth.rows; ++v)
        for (int u = 0; u < depth.cols; ++u) {
          const float z = depth.at<float>(v, u);
          if (!(z > 0)) continue;
          const Eigen::Vector3d p = T_world_camera0 * K.Unproject(u, v, z);
          for (int a = 0; a < 3; ++a) xs[a].push_back(static_cast<float>(p[a]));
        }
      for (int a = 0; a < 3; ++a) {
        auto& x = xs[a];
        const std::size_t n = x.size();
        const std::size_t i0 = n / 500, i1 = n - 1 - n / 500;  // 0.2 / 99.8 percentiles
        std::nth_element(x.begin(), x.begin() + i0, x.end());
        lo[a] = x[i0];
        std::nth_element(x.begin(), x.begin() + i1, x.end());
        hi[a] = x[i1];
      }
      lo.array() -= opt.bounds_margin;
      hi.array() += opt.bounds_margin;
    } else {
      lo = opt.bounds_min;
      hi = opt.bounds_max;
    }
    TsdfVolumeOptions vo = TsdfVolumeOptions::FromBounds(lo, hi, opt.voxel_size);
    vo.truncation_voxels = opt.truncation_voxels;
    vo.max_weight = opt.max_weight;
    vo.channel_max_weight = opt.channel_max_weight;
    if (opt.temperature) {
      vo.channels = {VolumeChannel{"temperature", static_cast<float>(pouring_c)}};
      vo.thermal_channel = "temperature";
    } else {
      vo.channels.clear();
      vo.thermal_channel.clear();
    }
    if (vo.num_voxels() > opt.max_voxels) {
      std::ostringstream os;
      os << "VolumetricFusion: the volume over the first frame's bounds (" << (hi - lo).transpose() << " m at "
         << opt.voxel_size << " m voxels = " << vo.dims[0] << " x " << vo.dims[1] << " x " << vo.dims[2]
         << " voxels) exceeds max_voxels = " << opt.max_voxels
         << "; use a larger voxel_size, a smaller max_depth or explicit bounds";
      return Status(StatusCode::kOutOfMemory, os.str());
    }
    auto vol = TsdfVolume::Create(ctx, vo);
    if (!vol.ok()) return Prefix(vol.status(), "VolumetricFusion: volume");
    volume.emplace(std::move(vol).value());
    GridDeformationFieldOptions fo;
    fo.spacing = opt.node_spacing();
    fo.bounds_min = lo.array() - fo.spacing;
    fo.bounds_max = hi.array() + fo.spacing;
    fo.insertion_distance = opt.insertion_distance_voxels * opt.voxel_size;
    auto f = GridDeformationField::Create(ctx, fo);
    if (!f.ok()) return Prefix(f.status(), "VolumetricFusion: deformation field");
    field.emplace(std::move(f).value());
    field->SetGlobalMotion(T_world_camera0.inverse());
    return Status();
  }

  // Marching cubes of the canonical model -> samples (subsampled) on the backend.
  Status UpdateSamples(std::vector<Eigen::Vector3f>* all_vertices) {
    MeshExtractionOptions mo;
    mo.min_weight = opt.mesh_min_weight;
    auto mesh = volume->ExtractMesh(mo);
    if (!mesh.ok()) return Prefix(mesh.status(), "VolumetricFusion: marching cubes");
    mesh_vertices = mesh->num_vertices();
    const std::size_t n = mesh->num_vertices();
    const std::size_t stride = std::max<std::size_t>(1, (n + opt.max_samples - 1) / opt.max_samples);
    sample_points.clear();
    sample_normals.clear();
    for (std::size_t i = 0; i < n; i += stride) {
      sample_points.push_back(mesh->positions[i]);
      sample_normals.push_back(mesh->normals[i]);
    }
    std::vector<Float3> xp(sample_points.size()), np(sample_points.size());
    for (std::size_t i = 0; i < sample_points.size(); ++i) {
      xp[i] = ToFloat3(sample_points[i]);
      np[i] = ToFloat3(sample_normals[i]);
    }
    NRSLAM_RETURN_IF_ERROR(X.Resize(xp.size()));
    NRSLAM_RETURN_IF_ERROR(N.Resize(np.size()));
    if (!xp.empty()) {
      NRSLAM_RETURN_IF_ERROR(X.Upload(xp));
      NRSLAM_RETURN_IF_ERROR(N.Upload(np));
    }
    if (all_vertices) *all_vertices = std::move(mesh->positions);
    return Status();
  }

  // features: the frame's, when the anchors stage already detected them (else detected here).
  Status AddKeyframe(const FusionFrame& frame, const cv::Mat& depth, std::optional<FeatureSet> features) {
    NRSLAM_RETURN_IF_ERROR(field->Apply(X, W));
    auto w = W.ToHost();
    if (!w.ok()) return w.status();
    std::vector<Eigen::Vector3f> cam(w->size());
    for (std::size_t i = 0; i < w->size(); ++i) cam[i] = ToEigen((*w)[i]);
    auto map = MakeCanonicalMap(sample_points, cam, K);
    if (!map.ok()) return Prefix(map.status(), "VolumetricFusion: canonical map");
    if (!features) {
      auto f = keyframes->Detect(frame.color, K);
      if (!f.ok()) return Prefix(f.status(), "VolumetricFusion: keyframe features");
      features = std::move(f).value();
    }
    auto id = keyframes->AddKeyframe(std::move(*features), depth, K, std::move(map).value());
    return Prefix(id.status(), "VolumetricFusion: keyframe");
  }
};

VolumetricFusion::VolumetricFusion() : impl_(std::make_unique<Impl>()) {}
VolumetricFusion::VolumetricFusion(VolumetricFusion&&) noexcept = default;
VolumetricFusion& VolumetricFusion::operator=(VolumetricFusion&&) noexcept = default;
VolumetricFusion::~VolumetricFusion() = default;

Expected<VolumetricFusion> VolumetricFusion::Create(const Context& ctx, const CameraIntrinsics& intrinsics,
                                                    const VolumetricFusionOptions& options, const SE3& T_world_camera0) {
  if (!ctx.valid()) return InvalidArgument("VolumetricFusion::Create: invalid (empty) Context");
  NRSLAM_RETURN_IF_ERROR(Prefix(intrinsics.Validate(), "VolumetricFusion::Create: intrinsics"));
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  if (!T_world_camera0.matrix().allFinite()) return InvalidArgument("VolumetricFusion::Create: T_world_camera0 is not finite");
  VolumetricFusion f;
  Impl& m = *f.impl_;
  m.ctx = ctx;
  m.K = intrinsics;
  m.opt = options;
  m.T_world_camera0 = T_world_camera0;
  if (options.temperature) {
    auto p = ComputePouringTemperature(options.pouring);
    if (!p.ok()) return Prefix(p.status(), "VolumetricFusion::Create: pouring temperature");
    m.pouring_c = p->pouring_c;
  }
  NonRigidSolverOptions so = options.solver;
  if (so.method == NonRigidMethod::kAuto)
    so.method = ctx.is_cuda() ? NonRigidMethod::kGaussNewtonPcg : NonRigidMethod::kCeres;
  if (so.method == NonRigidMethod::kCeres && ctx.is_cuda())
    return Status(StatusCode::kUnavailable,
                  "VolumetricFusion::Create: solver.method = ceres runs on the CPU backend only (this context is CUDA)");
  auto icp = ProjectiveIcp::Create(ctx, options.icp);
  if (!icp.ok()) return icp.status();
  m.icp.emplace(std::move(icp).value());
  auto da = DenseAssociation::Create(ctx, options.association);
  if (!da.ok()) return da.status();
  m.assoc.emplace(std::move(da).value());
  auto sv = NonRigidSolver::Create(so);
  if (!sv.ok()) return sv.status();
  m.solver.emplace(std::move(sv).value());
  auto ka = KeyframeAnchors::Create(ctx, options.keyframes);
  if (!ka.ok()) return ka.status();
  m.keyframes.emplace(std::move(ka).value());
  auto mk = [&](auto& b) -> Status {
    auto e = std::remove_reference_t<decltype(b)>::Create(ctx, 0);
    if (!e.ok()) return e.status();
    b = std::move(e).value();
    return Status();
  };
  NRSLAM_RETURN_IF_ERROR(mk(m.X));
  NRSLAM_RETURN_IF_ERROR(mk(m.N));
  NRSLAM_RETURN_IF_ERROR(mk(m.W));
  NRSLAM_RETURN_IF_ERROR(mk(m.WN));
  NRSLAM_RETURN_IF_ERROR(mk(m.M));
  NRSLAM_RETURN_IF_ERROR(mk(m.depth_buf));
  return f;
}

FusionInputError VolumetricFusion::CheckFrame(const FusionFrame& frame) const {
  const Impl& m = *impl_;
  if (!std::isfinite(frame.timestamp)) return FusionInputError::kBadTimestamp;
  if (frame.intrinsics && !SameIntrinsics(*frame.intrinsics, m.K)) return FusionInputError::kIntrinsicsMismatch;
  if (frame.depth.empty()) return FusionInputError::kEmptyDepth;
  if (frame.depth.type() != CV_32FC1) return FusionInputError::kDepthType;
  if (!frame.color.empty() && frame.color.type() != CV_8UC3) return FusionInputError::kColorType;
  if (!frame.thermal.empty() && frame.thermal.type() != CV_32FC1) return FusionInputError::kThermalType;
  auto size_ok = [&](const cv::Mat& im) { return im.empty() || (im.cols == m.K.width && im.rows == m.K.height); };
  if (!size_ok(frame.depth) || !size_ok(frame.color) || !size_ok(frame.thermal)) return FusionInputError::kSizeMismatch;
  const float lo = static_cast<float>(m.opt.min_depth), hi = static_cast<float>(m.opt.max_depth);
  for (int v = 0; v < frame.depth.rows; ++v) {
    const float* row = frame.depth.ptr<float>(v);
    for (int u = 0; u < frame.depth.cols; ++u)
      if (std::isfinite(row[u]) && row[u] >= lo && row[u] <= hi) return FusionInputError::kNone;
  }
  return FusionInputError::kNoValidDepth;
}

Expected<FusionFrameResult> VolumetricFusion::Process(const FusionFrame& frame) {
  Impl& m = *impl_;
  const auto t_all = Clock::now();
  const FusionInputError err = CheckFrame(frame);
  if (err != FusionInputError::kNone) {
    std::ostringstream os;
    os << ToString(err) << ": VolumetricFusion::Process, frame " << m.frames << ": ";
    switch (err) {
      case FusionInputError::kEmptyDepth: os << "the depth image is empty"; break;
      case FusionInputError::kDepthType: os << "depth must be CV_32FC1 metres (type " << frame.depth.type() << ")"; break;
      case FusionInputError::kColorType: os << "colour must be CV_8UC3 BGR (type " << frame.color.type() << ")"; break;
      case FusionInputError::kThermalType: os << "thermal must be CV_32FC1 deg C (type " << frame.thermal.type() << ")"; break;
      case FusionInputError::kSizeMismatch:
        os << "image sizes (depth " << frame.depth.cols << "x" << frame.depth.rows << ", colour " << frame.color.cols << "x"
           << frame.color.rows << ", thermal " << frame.thermal.cols << "x" << frame.thermal.rows
           << ") must match the intrinsics " << m.K.width << "x" << m.K.height;
        break;
      case FusionInputError::kIntrinsicsMismatch: os << "the frame's intrinsics differ from the fusion's"; break;
      case FusionInputError::kNoValidDepth:
        os << "no pixel has finite depth in [" << m.opt.min_depth << ", " << m.opt.max_depth << "] m";
        break;
      case FusionInputError::kBadTimestamp: os << "the timestamp is not finite"; break;
      default: break;
    }
    return InvalidArgument(os.str());
  }
  FusionFrameResult r;
  r.index = m.frames;
  r.timestamp = frame.timestamp;
  const BackendKind be = m.ctx.backend();
  const cv::Mat depth = m.CleanDepth(frame.depth);
  const bool has_color = !frame.color.empty();
  auto stage = [&](const char* name, Clock::time_point t0, BackendKind b) { r.timings.push_back({name, MsSince(t0), b}); };

  RgbdObservation obs;
  obs.depth = depth;
  obs.color = frame.color;
  obs.thermal = m.opt.temperature ? frame.thermal : cv::Mat();
  obs.intrinsics = m.K;
  obs.T_world_camera = SE3();  // S maps canonical -> current camera

  std::optional<FeatureSet> frame_features;  // detected by the anchors stage, reused by a keyframe
  if (!m.initialised) {
    NRSLAM_RETURN_IF_ERROR(m.CreateModel(depth));
    auto t0 = Clock::now();
    auto st = m.volume->Integrate(obs, &*m.field);
    if (!st.ok()) {
      m.volume.reset();
      m.field.reset();
      return Prefix(st.status(), "VolumetricFusion::Process, frame 0: integration");
    }
    r.integration = *st;
    r.fused = true;
    stage("integrate", t0, st->backend);
    m.initialised = true;
  } else {
    // Depth on the backend for ICP and association.
    {
      NRSLAM_RETURN_IF_ERROR(m.depth_buf.Resize(static_cast<std::size_t>(m.K.width) * m.K.height));
      cv::Mat cont = depth.isContinuous() ? depth : depth.clone();
      NRSLAM_RETURN_IF_ERROR(m.depth_buf.Upload(
          std::span<const float>(cont.ptr<float>(0), static_cast<std::size_t>(m.K.width) * m.K.height)));
    }
    r.samples = m.sample_points.size();
    bool tracked = false;
    if (!m.sample_points.empty()) {
      auto t0 = Clock::now();
      NRSLAM_RETURN_IF_ERROR(m.field->Apply(m.X, m.W, &m.N, &m.WN));
      auto ir = m.icp->Align(m.W, m.WN, m.depth_buf, m.K, SE3());
      stage("icp", t0, be);
      if (ir.ok()) {
        r.icp_ran = true;
        r.icp = *ir;
        m.field->ComposeGlobalMotion(ir->pose);
        tracked = true;
      } else if (ir.status().code() == StatusCode::kNotConverged) {
        r.reason = "icp: " + ir.status().message();
      } else {
        return Prefix(ir.status(), "VolumetricFusion::Process, frame " + std::to_string(m.frames) + ": icp");
      }
    } else {
      r.reason = "no model samples";
    }
    if (tracked && m.opt.nonrigid && m.field->num_nodes() > 0) {
      std::vector<SparseAnchor> anchors;
      if (m.opt.anchors && has_color && m.keyframes->num_keyframes() > 0) {
        auto t0 = Clock::now();
        auto f = m.keyframes->Detect(frame.color, m.K);
        if (!f.ok()) return Prefix(f.status(), "VolumetricFusion::Process: anchors");
        frame_features = std::move(f).value();
        auto a = m.keyframes->Match(*frame_features, depth, m.K);
        stage("anchors", t0, frame_features->backend);
        if (!a.ok()) return Prefix(a.status(), "VolumetricFusion::Process: anchors");
        anchors = std::move(a).value();
      }
      r.anchors = anchors.size();
      for (int round = 0; round < m.opt.rounds; ++round) {
        auto t0 = Clock::now();
        NRSLAM_RETURN_IF_ERROR(m.field->Apply(m.X, m.W, &m.N, &m.WN));
        auto as = m.assoc->Associate(m.W, m.WN, m.depth_buf, m.K, SE3(), m.M);
        if (!as.ok()) return Prefix(as.status(), "VolumetricFusion::Process: association");
        r.association = *as;
        stage("association", t0, be);
        t0 = Clock::now();
        NonRigidProblem p;
        p.canonical_points = &m.X;
        p.dense = &m.M;
        p.anchors = anchors;
        p.frame = m.frames;
        auto sr = m.solver->Solve(*m.field, p);
        if (!sr.ok()) return Prefix(sr.status(), "VolumetricFusion::Process: solve");
        r.solve = *sr;
        r.solved = true;
        r.optimisation_steps += sr->iterations;
        stage("solve", t0, sr->backend);
      }
    } else if (tracked && m.opt.nonrigid) {
      r.reason = "no field nodes yet";
    }
    const bool enough = !m.opt.nonrigid || m.field->num_nodes() == 0 || r.optimisation_steps >= m.opt.min_optimisation_steps;
    if (tracked && enough) {
      auto t0 = Clock::now();
      auto st = m.volume->Integrate(obs, &*m.field);
      if (!st.ok()) return Prefix(st.status(), "VolumetricFusion::Process: integration");
      r.integration = *st;
      r.fused = true;
      stage("integrate", t0, st->backend);
    } else if (tracked) {
      r.reason = "fewer than min_optimisation_steps = " + std::to_string(m.opt.min_optimisation_steps) +
                 " optimisation steps (" + std::to_string(r.optimisation_steps) + ")";
    }
  }

  // The model for the next frame, node insertion, keyframes.
  if (r.fused) {
    auto t0 = Clock::now();
    std::vector<Eigen::Vector3f> verts;
    NRSLAM_RETURN_IF_ERROR(m.UpdateSamples(m.opt.nonrigid ? &verts : nullptr));
    stage("mesh", t0, be);
    if (m.opt.nonrigid && !verts.empty()) {
      t0 = Clock::now();
      auto ins = m.field->InsertNodes(verts);
      if (!ins.ok()) return Prefix(ins.status(), "VolumetricFusion::Process: node insertion");
      r.inserted = *ins;
      stage("insert_nodes", t0, BackendKind::kCpu);
    }
    if (m.opt.nonrigid && m.opt.anchors && has_color && !m.sample_points.empty() &&
        m.frames % m.opt.keyframe_interval == 0) {
      t0 = Clock::now();
      NRSLAM_RETURN_IF_ERROR(m.AddKeyframe(frame, depth, std::move(frame_features)));
      r.keyframe = true;
      stage("keyframe", t0, BackendKind::kCpu);
    }
  }
  r.mesh_vertices = m.mesh_vertices;
  r.nodes = m.field->num_nodes();
  r.T_world_camera = m.field->global_motion().inverse();
  ++m.frames;
  r.total_ms = MsSince(t_all);
  return r;
}

Expected<TriangleMesh> VolumetricFusion::CanonicalMesh() const {
  const Impl& m = *impl_;
  if (!m.initialised) return TriangleMesh{};
  MeshExtractionOptions mo;
  mo.min_weight = m.opt.mesh_min_weight;
  return m.volume->ExtractMesh(mo);
}

Expected<TriangleMesh> VolumetricFusion::Deform(const TriangleMesh& canonical) const {
  const Impl& m = *impl_;
  if (!m.initialised) return Status(StatusCode::kFailedPrecondition, "VolumetricFusion::Deform: no frame processed yet");
  TriangleMesh out = canonical;
  if (canonical.empty()) return out;
  std::vector<Eigen::Vector3f> nrm;
  auto p = canonical.normals.empty() ? m.field->ApplyHost(canonical.positions)
                                     : m.field->ApplyHost(canonical.positions, &nrm, canonical.normals);
  if (!p.ok()) return Prefix(p.status(), "VolumetricFusion::Deform");
  const SE3 Twc = m.field->global_motion().inverse();
  const Eigen::Matrix3f R = Twc.rotation_matrix().cast<float>();
  const Eigen::Vector3f t = Twc.translation().cast<float>();
  for (std::size_t i = 0; i < p->size(); ++i) out.positions[i] = R * (*p)[i] + t;
  if (!canonical.normals.empty())
    for (std::size_t i = 0; i < nrm.size(); ++i) out.normals[i] = (R * nrm[i]).normalized();
  return out;
}

Expected<TriangleMesh> VolumetricFusion::DeformedMesh() const {
  auto c = CanonicalMesh();
  if (!c.ok()) return c.status();
  return Deform(*c);
}

int VolumetricFusion::frames_processed() const { return impl_->frames; }
bool VolumetricFusion::initialised() const { return impl_->initialised; }
const VolumetricFusionOptions& VolumetricFusion::options() const { return impl_->opt; }
const CameraIntrinsics& VolumetricFusion::intrinsics() const { return impl_->K; }
const Context& VolumetricFusion::context() const { return impl_->ctx; }
const TsdfVolume& VolumetricFusion::volume() const { return *impl_->volume; }
const GridDeformationField& VolumetricFusion::field() const { return *impl_->field; }
SE3 VolumetricFusion::T_world_camera() const {
  return impl_->initialised ? impl_->field->global_motion().inverse() : impl_->T_world_camera0;
}
double VolumetricFusion::pouring_temperature_c() const { return impl_->pouring_c; }

// ---- surface comparison --------------------------------------------------------------------

namespace {

// Nearest neighbour in a point set: uniform cells, searched ring by ring out to a radius.
class NearestGrid {
 public:
  NearestGrid(const std::vector<Eigen::Vector3f>& pts, float cell) : pts_(pts), cell_(cell) {
    order_.resize(pts.size());
    std::vector<std::uint64_t> keys(pts.size());
    for (std::size_t i = 0; i < pts.size(); ++i) keys[i] = Key(Cell(pts[i]));
    for (std::size_t i = 0; i < pts.size(); ++i) order_[i] = static_cast<int>(i);
    std::sort(order_.begin(), order_.end(), [&](int a, int b) { return keys[a] < keys[b]; });
    for (std::size_t s = 0; s < order_.size();) {
      std::size_t e = s;
      while (e < order_.size() && keys[order_[e]] == keys[order_[s]]) ++e;
      ranges_[keys[order_[s]]] = {static_cast<int>(s), static_cast<int>(e - s)};
      s = e;
    }
  }
  // Nearest point within `radius`, or -1.
  int Nearest(const Eigen::Vector3f& q, float radius, float* dist) const {
    const Eigen::Vector3i c = Cell(q);
    const int rings = static_cast<int>(std::ceil(radius / cell_));
    int best = -1;
    float bd2 = radius * radius;
    for (int r = 0; r <= rings; ++r) {
      // Points in ring r are at least (r - 1) * cell away.
      const float lb = std::max(0.f, (r - 1) * cell_);
      if (best >= 0 && lb * lb > bd2) break;
      for (int dz = -r; dz <= r; ++dz)
        for (int dy = -r; dy <= r; ++dy)
          for (int dx = -r; dx <= r; ++dx) {
            if (std::max({std::abs(dx), std::abs(dy), std::abs(dz)}) != r) continue;
            auto it = ranges_.find(Key(c + Eigen::Vector3i(dx, dy, dz)));
            if (it == ranges_.end()) continue;
            for (int k = it->second.first; k < it->second.first + it->second.second; ++k) {
              const int i = order_[k];
              const float d2 = (pts_[i] - q).squaredNorm();
              if (d2 <= bd2) {
                bd2 = d2;
                best = i;
              }
            }
          }
    }
    *dist = std::sqrt(bd2);
    return best;
  }

 private:
  Eigen::Vector3i Cell(const Eigen::Vector3f& p) const { return (p / cell_).array().floor().cast<int>(); }
  static std::uint64_t Key(const Eigen::Vector3i& c) {
    return (static_cast<std::uint64_t>(c.x() + (1 << 20)) << 42) | (static_cast<std::uint64_t>(c.y() + (1 << 20)) << 21) |
           static_cast<std::uint64_t>(c.z() + (1 << 20));
  }
  const std::vector<Eigen::Vector3f>& pts_;
  float cell_;
  std::vector<int> order_;
  std::unordered_map<std::uint64_t, std::pair<int, int>> ranges_;
};

DistanceStats Stats(std::vector<double> d, std::size_t beyond) {
  DistanceStats s;
  s.beyond = beyond;
  s.points = d.size();
  if (d.empty()) return s;
  double sum = 0, sum2 = 0;
  for (double x : d) {
    sum += x;
    sum2 += x * x;
  }
  s.mean_mm = sum / d.size() * 1e3;
  s.rms_mm = std::sqrt(sum2 / d.size()) * 1e3;
  std::sort(d.begin(), d.end());
  s.median_mm = d[d.size() / 2] * 1e3;
  s.p90_mm = d[static_cast<std::size_t>(0.9 * (d.size() - 1))] * 1e3;
  return s;
}

}  // namespace

Expected<SurfaceComparison> CompareSurfaces(const TriangleMesh& mesh, const PointCloud& reference,
                                            const SurfaceComparisonOptions& o) {
  NRSLAM_RETURN_IF_ERROR(o.Validate());
  if (mesh.empty()) return InvalidArgument("CompareSurfaces: the mesh is empty");
  if (reference.empty()) return InvalidArgument("CompareSurfaces: the reference is empty");
  for (std::size_t i = 0; i < mesh.positions.size(); ++i)
    if (!mesh.positions[i].allFinite())
      return InvalidArgument("CompareSurfaces: mesh vertex " + std::to_string(i) + " is not finite");
  for (std::size_t i = 0; i < reference.positions.size(); ++i)
    if (!reference.positions[i].allFinite())
      return InvalidArgument("CompareSurfaces: reference point " + std::to_string(i) + " is not finite");
  for (const auto& t : mesh.triangles)
    for (int k : t)
      if (k < 0 || static_cast<std::size_t>(k) >= mesh.num_vertices())
        return InvalidArgument("CompareSurfaces: a triangle indexes a vertex out of range");
  const float maxd = static_cast<float>(o.max_distance);
  const float cell = static_cast<float>(std::max(4 * o.sample_spacing, o.max_distance / 8));
  SurfaceComparison out;
  // Accuracy + temperature.
  const NearestGrid ref_grid(reference.positions, cell);
  const auto mt = mesh.scalars.find("temperature");
  const auto rt = reference.scalars.find("temperature");
  out.has_temperature = mt != mesh.scalars.end() && rt != reference.scalars.end();
  std::vector<double> d, te;
  std::size_t beyond = 0;
  for (std::size_t i = 0; i < mesh.num_vertices(); ++i) {
    float dist = 0;
    const int j = ref_grid.Nearest(mesh.positions[i], maxd, &dist);
    if (j < 0) {
      ++beyond;
      continue;
    }
    d.push_back(dist);
    if (out.has_temperature) {
      const double a = mt->second[i], b = rt->second[j];
      if (std::isfinite(a) && std::isfinite(b)) te.push_back(a - b);
    }
  }
  out.accuracy = Stats(std::move(d), beyond);
  if (out.has_temperature && !te.empty()) {
    float lo = std::numeric_limits<float>::max(), hi = -lo;
    for (float v : rt->second)
      if (std::isfinite(v)) {
        lo = std::min(lo, v);
        hi = std::max(hi, v);
      }
    out.temperature_range_c = hi - lo;
    double s = 0, s2 = 0;
    std::vector<double> a;
    for (double e : te) {
      s += std::abs(e);
      s2 += e * e;
      a.push_back(std::abs(e));
    }
    std::sort(a.begin(), a.end());
    out.temperature_mean_abs_c = s / te.size();
    out.temperature_rms_c = std::sqrt(s2 / te.size());
    out.temperature_median_abs_c = a[a.size() / 2];
    out.temperature_p90_abs_c = a[static_cast<std::size_t>(0.9 * (a.size() - 1))];
    out.temperature_error_pct = out.temperature_range_c > 0 ? 100.0 * out.temperature_mean_abs_c / out.temperature_range_c : 0;
  } else {
    out.has_temperature = false;
  }
  // Completeness: reference -> mesh surface (triangles sampled).
  std::vector<Eigen::Vector3f> samples = mesh.positions;
  const double sp = o.sample_spacing;
  for (const auto& t : mesh.triangles) {
    const Eigen::Vector3f a = mesh.positions[t[0]], b = mesh.positions[t[1]], c = mesh.positions[t[2]];
    const double e = std::max({(b - a).norm(), (c - b).norm(), (a - c).norm()});
    const int n = static_cast<int>(std::ceil(e / sp));
    if (n <= 1) continue;
    for (int i = 0; i <= n; ++i)
      for (int j = 0; i + j <= n; ++j) {
        if ((i == 0 && j == 0) || (i == n) || (j == n)) continue;  // the corners are vertices
        const float u = static_cast<float>(i) / n, v = static_cast<float>(j) / n;
        samples.push_back(a + u * (b - a) + v * (c - a));
      }
  }
  const NearestGrid mesh_grid(samples, cell);
  std::vector<double> dc;
  std::size_t beyond_c = 0, within_tol = 0;
  for (const auto& q : reference.positions) {
    float dist = 0;
    const int j = mesh_grid.Nearest(q, maxd, &dist);
    if (j < 0) {
      ++beyond_c;
      continue;
    }
    if (dist <= o.completeness_tolerance) ++within_tol;
    dc.push_back(dist);
  }
  out.completeness = Stats(std::move(dc), beyond_c);
  out.completeness_fraction = static_cast<double>(within_tol) / static_cast<double>(reference.size());
  return out;
}

}  // namespace nrslam
