#include "nrslam/mosaic/template_map.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <opencv2/imgproc.hpp>

#include "backends/mosaic_ops.hpp"
#include "context_impl.hpp"
#include "env_flag.hpp"
#include "nrslam/deformation/deformation_graph.hpp"
#include "validate.hpp"

namespace nrslam {

std::string_view ToString(ColorBlending b) {
  switch (b) {
    case ColorBlending::kMultiBand: return "multiband";
    case ColorBlending::kLinear: return "linear";
  }
  return "unknown";
}

Status TemplateMapOptions::Validate() const {
  constexpr const char* kOwner = "TemplateMapOptions";
  NRSLAM_OPTION_FINITE(kOwner, truncation_m);
  NRSLAM_OPTION_GT(kOwner, truncation_m, 0);
  NRSLAM_OPTION_FINITE(kOwner, weight_cap);
  NRSLAM_OPTION_GE(kOwner, weight_cap, 1);
  if (blending != ColorBlending::kMultiBand && blending != ColorBlending::kLinear)
    return InvalidArgument("TemplateMapOptions.blending = " + std::to_string(static_cast<int>(blending)) +
                           ": must be kMultiBand or kLinear");
  for (int k = 0; k < 3; ++k) {
    const double s = band_sigmas_px[k];
    if (!std::isfinite(s) || s <= 0 || s > 16)
      return InvalidArgument("TemplateMapOptions.band_sigmas_px[" + std::to_string(k) + "] = " + std::to_string(s) +
                             ": must be in (0, 16]");
    if (k > 0 && !(s > band_sigmas_px[k - 1]))
      return InvalidArgument("TemplateMapOptions.band_sigmas_px[" + std::to_string(k) + "] = " + std::to_string(s) +
                             ": must be > band_sigmas_px[" + std::to_string(k - 1) + "]");
  }
  NRSLAM_OPTION_FINITE(kOwner, coverage_radius_px);
  NRSLAM_OPTION_GE(kOwner, coverage_radius_px, 0.5);
  NRSLAM_OPTION_LE(kOwner, coverage_radius_px, 1.5);
  NRSLAM_OPTION_GE(kOwner, initial_capacity, 1u);
  NRSLAM_OPTION_GE(kOwner, max_points, 1u);
  NRSLAM_OPTION_LE(kOwner, max_points, std::size_t{0x7fffffff});
  NRSLAM_OPTION_GE(kOwner, canonical_iterations, 0);
  NRSLAM_OPTION_LE(kOwner, canonical_iterations, 10);
  NRSLAM_OPTION_FINITE(kOwner, min_depth_m);
  NRSLAM_OPTION_GT(kOwner, min_depth_m, 0);
  NRSLAM_OPTION_FINITE(kOwner, max_depth_m);
  NRSLAM_OPTION_GT(kOwner, max_depth_m, min_depth_m);
  NRSLAM_OPTION_FINITE(kOwner, splat_scale);
  NRSLAM_OPTION_GT(kOwner, splat_scale, 0);
  NRSLAM_OPTION_FINITE(kOwner, max_splat_px);
  NRSLAM_OPTION_GE(kOwner, max_splat_px, 1);
  return Status::Ok();
}

// ---- dispatch -----------------------------------------------------------------------------------

namespace {

#if NRSLAM_WITH_CUDA
#define NRSLAM_MOSAIC_DISPATCH(ctx, fn, ...) \
  ((ctx).is_cuda() ? backends::cuda::fn((ctx), __VA_ARGS__) : backends::cpu::fn((ctx), __VA_ARGS__))
#else
#define NRSLAM_MOSAIC_DISPATCH(ctx, fn, ...) backends::cpu::fn((ctx), __VA_ARGS__)
#endif

kernels::Rigid ToRigid(const SE3& T) {
  kernels::Rigid r;
  const Eigen::Matrix3d R = T.rotation_matrix();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) r.r[3 * i + j] = static_cast<float>(R(i, j));
    r.t[i] = static_cast<float>(T.translation()[i]);
  }
  return r;
}

kernels::Pinhole ToPinhole(const CameraIntrinsics& K) {
  kernels::Pinhole p;
  p.w = K.width;
  p.h = K.height;
  p.fx = static_cast<float>(K.fx);
  p.fy = static_cast<float>(K.fy);
  p.cx = static_cast<float>(K.cx);
  p.cy = static_cast<float>(K.cy);
  return p;
}

kernels::BlurKernel MakeBlur(double sigma) {
  kernels::BlurKernel k;
  k.radius = std::min(kernels::kMaxBlurRadius, static_cast<int>(std::ceil(3.0 * sigma)));
  double mass = 0;
  for (int j = 0; j <= k.radius; ++j) {
    k.w[j] = static_cast<float>(std::exp(-0.5 * j * j / (sigma * sigma)));
    mass += (j == 0 ? 1.0 : 2.0) * k.w[j];
  }
  k.inv_mass = static_cast<float>(1.0 / mass);
  return k;
}

// NRSLAM_MOSAIC_PROFILE=1: wall time of each step of Integrate (after a context synchronisation),
// printed to stderr per call.
bool MosaicProfileOn() {
  static const bool on = detail::EnvFlag("NRSLAM_MOSAIC_PROFILE");
  return on;
}
struct MosaicProfile {
  using Clock = std::chrono::steady_clock;
  const Context& ctx;
  bool on = MosaicProfileOn();
  Clock::time_point t = Clock::now();
  std::string line;
  void Lap(const char* what) {
    if (!on) return;
    (void)ctx.Synchronize();
    const auto now = Clock::now();
    char buf[64];
    std::snprintf(buf, sizeof buf, " %s %.2f", what, std::chrono::duration<double, std::milli>(now - t).count());
    line += buf;
    t = now;
  }
  void Print(std::size_t n) const {
    if (on) std::fprintf(stderr, "mosaic profile (ms, %zu points):%s\n", n, line.c_str());
  }
};

bool PoseFinite(const SE3& T) {
  return T.translation().allFinite() && T.rotation().coeffs().allFinite();
}

// Grows `b` to hold n elements: capacity doubles, so a per-frame loop reallocates O(log n) times.
template <typename T>
Status Grow(Buffer<T>& b, std::size_t n, std::size_t min_capacity, int* reallocs) {
  if (n > b.capacity()) {
    NRSLAM_RETURN_IF_ERROR(b.Resize(std::max({n, 2 * b.capacity(), min_capacity})));
    if (reallocs) ++*reallocs;
  }
  return b.Resize(n);
}

}  // namespace

// ---- implementation -----------------------------------------------------------------------------

class TemplateMap::Impl {
 public:
  Context ctx;
  TemplateMapOptions o;
  std::size_t n = 0;
  int reallocs = 0;
  IntegrationStats stats;

  // Point arrays (n elements each).
  Buffer<Float3> canon, normal, band[3];
  Buffer<float> cweight, tweight, radius;
  // Cached skinning of the first skin.num_points points.
  Skinning skin;
  bool skin_valid = false;

  // Work buffers (mutable: Render reuses them).
  mutable Buffer<Float3> warped, proj, tmp_xw, tmp_x0, tmp_warp;
  mutable Buffer<float> splat;
  mutable Buffer<std::uint8_t> img_bgr, state;
  mutable Buffer<float> img_depth, wmax, wsig[3], wtmp;
  mutable Buffer<Float3> img_color, img_normal, img_band[3], ctmp;
  mutable Buffer<std::uint64_t> zbuf;
  mutable Buffer<std::uint32_t> zmin;
  mutable Buffer<std::int32_t> new_offset, out_index;
  mutable Buffer<float> out_depth;
  mutable Buffer<std::uint8_t> out_bgr;

  kernels::MapPoints View() {
    kernels::MapPoints p;
    p.canon = canon.data();
    p.normal = normal.data();
    p.band0 = band[0].data();
    p.band1 = band[1].data();
    p.band2 = band[2].data();
    p.cweight = cweight.data();
    p.tweight = tweight.data();
    p.radius = radius.data();
    return p;
  }

  Status Init() {
    auto mk3 = [&](Buffer<Float3>& b) -> Status {
      auto e = Buffer<Float3>::Create(ctx, 0);
      if (!e.ok()) return e.status();
      b = std::move(e).value();
      return Status::Ok();
    };
    auto mk1 = [&](auto& b) -> Status {
      using B = std::decay_t<decltype(b)>;
      auto e = B::Create(ctx, 0);
      if (!e.ok()) return e.status();
      b = std::move(e).value();
      return Status::Ok();
    };
    for (Buffer<Float3>* b : {&canon, &normal, &band[0], &band[1], &band[2], &warped, &proj, &tmp_xw, &tmp_x0,
                              &tmp_warp, &img_color, &img_normal, &img_band[0], &img_band[1], &img_band[2], &ctmp})
      NRSLAM_RETURN_IF_ERROR(mk3(*b));
    for (Buffer<float>* b : {&cweight, &tweight, &radius, &splat, &img_depth, &wmax, &wsig[0], &wsig[1], &wsig[2],
                             &wtmp, &out_depth})
      NRSLAM_RETURN_IF_ERROR(mk1(*b));
    NRSLAM_RETURN_IF_ERROR(mk1(img_bgr));
    NRSLAM_RETURN_IF_ERROR(mk1(state));
    NRSLAM_RETURN_IF_ERROR(mk1(out_bgr));
    NRSLAM_RETURN_IF_ERROR(mk1(zbuf));
    NRSLAM_RETURN_IF_ERROR(mk1(zmin));
    NRSLAM_RETURN_IF_ERROR(mk1(new_offset));
    NRSLAM_RETURN_IF_ERROR(mk1(out_index));
    // Reserve the initial capacity of the point arrays.
    const std::size_t c = o.initial_capacity;
    for (Buffer<Float3>* b : {&canon, &normal, &band[0], &band[1], &band[2]}) {
      NRSLAM_RETURN_IF_ERROR(b->Resize(c));
      NRSLAM_RETURN_IF_ERROR(b->Resize(0));
    }
    for (Buffer<float>* b : {&cweight, &tweight, &radius}) {
      NRSLAM_RETURN_IF_ERROR(b->Resize(c));
      NRSLAM_RETURN_IF_ERROR(b->Resize(0));
    }
    return Status::Ok();
  }

  Status ResizePoints(std::size_t m) {
    const std::size_t before = canon.capacity();
    int dummy = 0;
    for (Buffer<Float3>* b : {&canon, &normal, &band[0], &band[1], &band[2]})
      NRSLAM_RETURN_IF_ERROR(Grow(*b, m, o.initial_capacity, &dummy));
    for (Buffer<float>* b : {&cweight, &tweight, &radius})
      NRSLAM_RETURN_IF_ERROR(Grow(*b, m, o.initial_capacity, &dummy));
    if (canon.capacity() != before) ++reallocs;
    n = m;
    return Status::Ok();
  }

  Status CheckDeformation(const DeformationGraph* graph, const Buffer<Float3>* disp, const char* fn) const {
    if (graph == nullptr) {
      if (disp != nullptr && !disp->empty())
        return InvalidArgument(std::string(fn) + ": node_displacements given without a graph");
      return Status::Ok();
    }
    if (graph->num_nodes() == 0) return InvalidArgument(std::string(fn) + ": the graph has no nodes (not built)");
    if (graph->context().backend() != ctx.backend())
      return InvalidArgument(std::string(fn) + ": the graph lives on backend " +
                             std::string(ToString(graph->context().backend())) + ", the map on " +
                             std::string(ToString(ctx.backend())));
    if (disp == nullptr) return InvalidArgument(std::string(fn) + ": a graph was given without node_displacements");
    if (disp->size() != static_cast<std::size_t>(graph->num_nodes()))
      return InvalidArgument(std::string(fn) + ": node_displacements has " + std::to_string(disp->size()) +
                             " entries, the graph " + std::to_string(graph->num_nodes()) + " nodes");
    if (disp->memory() != (ctx.is_cuda() ? MemoryKind::kCuda : MemoryKind::kHost))
      return InvalidArgument(std::string(fn) + ": node_displacements are not in the memory of the map's backend");
    return Status::Ok();
  }

  // Makes the skinning cover all n points for `graph`. When the graph only grew since the cache
  // was computed, just the points near its new nodes are recomputed (DeformationGraph::UpdateSkinning).
  Status UpdateSkinning(const DeformationGraph& graph) {
    if (skin_valid && skin.graph_id == graph.id() && skin.num_points == n) {
      if (skin.num_nodes == static_cast<std::size_t>(graph.num_nodes())) return Status::Ok();
      auto r = graph.UpdateSkinning(canon, skin);
      if (!r.ok()) return r.status().Prepend("TemplateMap: skinning update");
      return Status::Ok();
    }
    auto s = graph.ComputeSkinning(canon);
    if (!s.ok()) return s.status().Prepend("TemplateMap: skinning");
    skin = std::move(s).value();
    skin_valid = true;
    return Status::Ok();
  }

  // Appends skinning rows computed for points [first, n) (canonical positions in canon).
  Status AppendSkinning(const Skinning& tail) {
    const std::size_t first = skin.num_points, k = static_cast<std::size_t>(skin.k);
    const std::size_t m = tail.num_points;
    NRSLAM_RETURN_IF_ERROR(Grow(skin.node_index, (first + m) * k, 0, nullptr));
    NRSLAM_RETURN_IF_ERROR(Grow(skin.weight, (first + m) * k, 0, nullptr));
    if (m > 0) {
      NRSLAM_RETURN_IF_ERROR(detail::CopyWithinBackend(ctx, skin.node_index.data() + first * k,
                                                       tail.node_index.data(), m * k * sizeof(std::int32_t)));
      NRSLAM_RETURN_IF_ERROR(
          detail::CopyWithinBackend(ctx, skin.weight.data() + first * k, tail.weight.data(), m * k * sizeof(float)));
    }
    skin.num_points = first + m;
    skin.num_unbound += tail.num_unbound;
    return Status::Ok();
  }

  // Deformed world positions of all points (or canon when rigid).
  Expected<const Float3*> Deformed(const DeformationGraph* graph, const Buffer<Float3>* disp) {
    if (graph == nullptr || n == 0) return static_cast<const Float3*>(canon.data());
    NRSLAM_RETURN_IF_ERROR(UpdateSkinning(*graph));
    Status s = WarpPoints(skin, canon, *disp, warped);
    if (!s.ok()) return s.Prepend("TemplateMap: warp");
    return static_cast<const Float3*>(warped.data());
  }

  Status Integrate(const cv::Mat& color, const cv::Mat& depth, const CameraIntrinsics& K, const SE3& T_wc,
                   const DeformationGraph* graph, const Buffer<Float3>* disp);
  Expected<TemplateRender> Render(const CameraIntrinsics& K, const SE3& T_wc, const DeformationGraph* graph,
                                  const Buffer<Float3>* disp);
};

namespace {

Status CheckImages(const cv::Mat& color, const cv::Mat& depth, const CameraIntrinsics& K, const char* fn) {
  Status ks = K.Validate();
  if (!ks.ok()) return ks.Prepend(std::string(fn) + ": intrinsics");
  if (color.empty()) return InvalidArgument(std::string(fn) + ": the colour image is empty");
  if (color.type() != CV_8UC3)
    return InvalidArgument(std::string(fn) + ": the colour image must be CV_8UC3 (BGR), got type " +
                           std::to_string(color.type()));
  if (depth.empty()) return InvalidArgument(std::string(fn) + ": the depth image is empty");
  if (depth.type() != CV_32FC1)
    return InvalidArgument(std::string(fn) + ": the depth image must be CV_32FC1 (metres), got type " +
                           std::to_string(depth.type()));
  if (color.cols != K.width || color.rows != K.height)
    return InvalidArgument(std::string(fn) + ": the colour image is " + std::to_string(color.cols) + "x" +
                           std::to_string(color.rows) + ", the intrinsics " + std::to_string(K.width) + "x" +
                           std::to_string(K.height));
  if (depth.cols != K.width || depth.rows != K.height)
    return InvalidArgument(std::string(fn) + ": the depth image is " + std::to_string(depth.cols) + "x" +
                           std::to_string(depth.rows) + ", the intrinsics " + std::to_string(K.width) + "x" +
                           std::to_string(K.height));
  if (K.width < 3 || K.height < 3) return InvalidArgument(std::string(fn) + ": images must be at least 3x3");
  return Status::Ok();
}

}  // namespace

Status TemplateMap::Impl::Integrate(const cv::Mat& color, const cv::Mat& depth_in, const CameraIntrinsics& K,
                                    const SE3& T_wc, const DeformationGraph* graph, const Buffer<Float3>* disp) {
  constexpr const char* kFn = "TemplateMap::Integrate";
  const auto t0 = std::chrono::steady_clock::now();
  MosaicProfile prof{ctx, MosaicProfileOn(), std::chrono::steady_clock::now(), {}};
  NRSLAM_RETURN_IF_ERROR(CheckImages(color, depth_in, K, kFn));
  if (!PoseFinite(T_wc)) return InvalidArgument(std::string(kFn) + ": T_world_camera is not finite");
  NRSLAM_RETURN_IF_ERROR(CheckDeformation(graph, disp, kFn));

  IntegrationStats st;
  st.points_before = n;
  const int w = K.width, h = K.height;
  const std::size_t npix = static_cast<std::size_t>(w) * h;
  const bool mbb = o.blending == ColorBlending::kMultiBand;

  // Depth: non-finite values become 0 (no depth) before upload.
  cv::Mat depth = depth_in.isContinuous() ? depth_in : depth_in.clone();
  cv::Mat col = color.isContinuous() ? color : color.clone();
  cv::Mat depth_clean;
  if (cv::checkRange(depth, true)) {
    depth_clean = depth;
  } else {
    depth_clean = depth.clone();
    cv::patchNaNs(depth_clean, 0.0);
    depth_clean.setTo(0.f, depth_clean > 1e30f);
    depth_clean.setTo(0.f, depth_clean < -1e30f);
  }
  NRSLAM_RETURN_IF_ERROR(img_bgr.Upload({col.ptr<std::uint8_t>(), npix * 3}));
  NRSLAM_RETURN_IF_ERROR(img_depth.Upload({depth_clean.ptr<float>(), npix}));
  for (Buffer<Float3>* b : {&img_color, &img_normal, &img_band[0], &img_band[1], &img_band[2], &ctmp})
    NRSLAM_RETURN_IF_ERROR(b->Resize(npix));
  for (Buffer<float>* b : {&wmax, &wsig[0], &wsig[1], &wsig[2], &wtmp}) NRSLAM_RETURN_IF_ERROR(b->Resize(npix));
  NRSLAM_RETURN_IF_ERROR(state.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(zbuf.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(new_offset.Resize(npix));
  prof.Lap("upload");

  const float trunc = static_cast<float>(o.truncation_m);
  kernels::PrepArgs pa;
  pa.K = ToPinhole(K);
  pa.bgr = img_bgr.data();
  pa.depth = img_depth.data();
  pa.dmin = static_cast<float>(o.min_depth_m);
  pa.dmax = static_cast<float>(o.max_depth_m);
  pa.band = trunc;
  pa.color = mbb ? img_color.data() : img_band[0].data();
  pa.normal = img_normal.data();
  NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicPrep, pa));
  prof.Lap("prep");
  if (mbb) {
    const auto g0 = MakeBlur(o.band_sigmas_px[0]), g1 = MakeBlur(o.band_sigmas_px[1]);
    NRSLAM_RETURN_IF_ERROR(
        NRSLAM_MOSAIC_DISPATCH(ctx, MosaicBlur3, g0, img_color.data(), ctmp.data(), img_band[1].data(), w, h));
    NRSLAM_RETURN_IF_ERROR(
        NRSLAM_MOSAIC_DISPATCH(ctx, MosaicBlur3, g1, img_color.data(), ctmp.data(), img_band[2].data(), w, h));
    NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicSplitBands, img_color.data(), img_band[1].data(),
                                                  img_band[2].data(), img_band[0].data(), npix));
  }
  prof.Lap("bands");

  if (graph != nullptr && n > 0) NRSLAM_RETURN_IF_ERROR(UpdateSkinning(*graph));
  prof.Lap("skin");
  auto xw = Deformed(graph, disp);
  prof.Lap("warp");
  if (!xw.ok()) return xw.status();
  NRSLAM_RETURN_IF_ERROR(proj.Resize(n));

  kernels::IntegrateArgs a;
  a.K = pa.K;
  a.T_cw = ToRigid(T_wc.inverse());
  a.T_wc = ToRigid(T_wc);
  a.dmin = pa.dmin;
  a.dmax = pa.dmax;
  a.trunc = trunc;
  a.weight_cap = static_cast<float>(o.weight_cap);
  a.cover2 = static_cast<float>(o.coverage_radius_px * o.coverage_radius_px);
  a.border = o.border_confidence;
  a.multiband = mbb;
  a.num_points = n;
  a.xw = *xw;
  a.p = View();
  a.proj = proj.data();
  a.depth = img_depth.data();
  a.normal_img = img_normal.data();
  for (int k = 0; k < 3; ++k) {
    a.band_img[k] = img_band[k].data();
    a.wsig[k] = wsig[k].data();
  }
  a.zbuf = zbuf.data();
  a.state = state.data();
  a.wmax = mbb ? wmax.data() : nullptr;
  a.new_offset = new_offset.data();

  backends::MosaicCounts counts;
  NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicProject, a, &counts));
  prof.Lap("project");
  NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicClassify, a, &counts));
  prof.Lap("classify");
  if (mbb) {
    for (int k = 0; k < 3; ++k) {
      const auto g = MakeBlur(o.band_sigmas_px[k]);
      NRSLAM_RETURN_IF_ERROR(
          NRSLAM_MOSAIC_DISPATCH(ctx, MosaicBlur1, g, wmax.data(), wtmp.data(), wsig[k].data(), w, h));
    }
  }
  prof.Lap("wblur");
  NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicMerge, a, &counts));
  prof.Lap("merge");

  // New points.
  const std::size_t room = o.max_points > n ? o.max_points - n : 0;
  const std::size_t add = std::min(room, counts.added);
  st.points_dropped = counts.added - add;
  if (add > 0) {
    const std::size_t first = n;
    NRSLAM_RETURN_IF_ERROR(ResizePoints(n + add));
    prof.Lap("resize");
    a.p = View();
    a.first_new = first;
    a.max_new = add;
    NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicNewPoints, a));
    prof.Lap("new");
    if (graph != nullptr) {
      // Canonical positions: x0 + sum_i w_i(x0) d_i = xw by fixed-point iterations.
      NRSLAM_RETURN_IF_ERROR(tmp_xw.Resize(add));
      NRSLAM_RETURN_IF_ERROR(tmp_x0.Resize(add));
      NRSLAM_RETURN_IF_ERROR(
          detail::CopyWithinBackend(ctx, tmp_xw.data(), canon.data() + first, add * sizeof(Float3)));
      NRSLAM_RETURN_IF_ERROR(
          detail::CopyWithinBackend(ctx, tmp_x0.data(), canon.data() + first, add * sizeof(Float3)));
      for (int it = 0; it < o.canonical_iterations; ++it) {
        auto s = graph->ComputeSkinning(tmp_x0);
        if (!s.ok()) return s.status().Prepend("TemplateMap: skinning of new points");
        NRSLAM_RETURN_IF_ERROR(WarpPoints(*s, tmp_x0, *disp, tmp_warp));
        NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicFixedPoint, tmp_xw.data(), tmp_warp.data(),
                                                      tmp_x0.data(), add));
      }
      prof.Lap("fixpoint");
      NRSLAM_RETURN_IF_ERROR(
          detail::CopyWithinBackend(ctx, canon.data() + first, tmp_x0.data(), add * sizeof(Float3)));
      auto s = graph->ComputeSkinning(tmp_x0);
      if (!s.ok()) return s.status().Prepend("TemplateMap: skinning of new points");
      prof.Lap("newskin");
      // The cache is current for `graph` (Deformed() ran), so the new rows extend it.
      if (skin_valid && skin.graph_id == graph->id() && skin.num_points == first) {
        NRSLAM_RETURN_IF_ERROR(AppendSkinning(*s));
      } else {
        skin_valid = false;
      }
    }
  }
  NRSLAM_RETURN_IF_ERROR(ctx.Synchronize());
  prof.Lap("append");
  if (prof.on) {
    char buf[128];
    std::snprintf(buf, sizeof buf, " | projected %zu merged %zu conflicts %zu new %zu colour %zu", counts.projected,
                  counts.merged, counts.conflicts, counts.added, counts.color_updated);
    prof.line += buf;
  }
  prof.Print(n);
  st.projected = counts.projected;
  st.merged = counts.merged;
  st.conflicts = counts.conflicts;
  st.color_updated = counts.color_updated;
  st.points_added = add;
  st.points_after = n;
  st.ms_total = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  stats = st;
  return Status::Ok();
}

Expected<TemplateRender> TemplateMap::Impl::Render(const CameraIntrinsics& K, const SE3& T_wc,
                                                   const DeformationGraph* graph, const Buffer<Float3>* disp) {
  constexpr const char* kFn = "TemplateMap::Render";
  Status ks = K.Validate();
  if (!ks.ok()) return ks.Prepend(std::string(kFn) + ": intrinsics");
  if (!PoseFinite(T_wc)) return InvalidArgument(std::string(kFn) + ": T_world_camera is not finite");
  NRSLAM_RETURN_IF_ERROR(CheckDeformation(graph, disp, kFn));
  const std::size_t npix = static_cast<std::size_t>(K.width) * K.height;
  auto xw = Deformed(graph, disp);
  if (!xw.ok()) return xw.status();
  NRSLAM_RETURN_IF_ERROR(proj.Resize(n));
  NRSLAM_RETURN_IF_ERROR(splat.Resize(n));
  NRSLAM_RETURN_IF_ERROR(zmin.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(zbuf.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(out_bgr.Resize(npix * 3));
  NRSLAM_RETURN_IF_ERROR(out_depth.Resize(npix));
  NRSLAM_RETURN_IF_ERROR(out_index.Resize(npix));
  kernels::RenderArgs r;
  r.K = ToPinhole(K);
  r.T_cw = ToRigid(T_wc.inverse());
  r.dmin = static_cast<float>(o.min_depth_m);
  r.band = static_cast<float>(o.truncation_m);
  r.splat_scale = static_cast<float>(o.splat_scale);
  r.max_splat = static_cast<float>(o.max_splat_px);
  r.num_points = n;
  r.xw = *xw;
  r.radius = radius.data();
  r.band0 = band[0].data();
  r.band1 = band[1].data();
  r.band2 = band[2].data();
  r.proj = proj.data();
  r.splat = splat.data();
  r.zmin = zmin.data();
  r.best = zbuf.data();
  r.out_bgr = out_bgr.data();
  r.out_depth = out_depth.data();
  r.out_index = out_index.data();
  NRSLAM_RETURN_IF_ERROR(NRSLAM_MOSAIC_DISPATCH(ctx, MosaicRender, r));
  TemplateRender out;
  out.color_bgr8.create(K.height, K.width, CV_8UC3);
  out.depth_m.create(K.height, K.width, CV_32FC1);
  out.point_index.create(K.height, K.width, CV_32SC1);
  NRSLAM_RETURN_IF_ERROR(out_bgr.Download({out.color_bgr8.ptr<std::uint8_t>(), npix * 3}));
  NRSLAM_RETURN_IF_ERROR(out_depth.Download({out.depth_m.ptr<float>(), npix}));
  NRSLAM_RETURN_IF_ERROR(out_index.Download({out.point_index.ptr<std::int32_t>(), npix}));
  return out;
}

// ---- public API ---------------------------------------------------------------------------------

Expected<TemplateMap> TemplateMap::Create(const Context& ctx, const TemplateMapOptions& options) {
  if (!ctx.valid()) return InvalidArgument("TemplateMap::Create: the context is empty");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  auto impl = std::make_unique<Impl>();
  impl->ctx = ctx;
  impl->o = options;
  NRSLAM_RETURN_IF_ERROR(impl->Init());
  return TemplateMap(std::move(impl));
}

TemplateMap::TemplateMap(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
TemplateMap::TemplateMap(TemplateMap&&) noexcept = default;
TemplateMap& TemplateMap::operator=(TemplateMap&&) noexcept = default;
TemplateMap::~TemplateMap() = default;

Status TemplateMap::Integrate(const cv::Mat& color_bgr8, const cv::Mat& depth_m, const CameraIntrinsics& K,
                              const SE3& T_world_camera, const DeformationGraph* graph,
                              const Buffer<Float3>* node_displacements) {
  return impl_->Integrate(color_bgr8, depth_m, K, T_world_camera, graph, node_displacements);
}

Expected<TemplateRender> TemplateMap::Render(const CameraIntrinsics& K, const SE3& T_world_camera,
                                             const DeformationGraph* graph,
                                             const Buffer<Float3>* node_displacements) const {
  return impl_->Render(K, T_world_camera, graph, node_displacements);
}

Expected<PointCloud> TemplateMap::ToPointCloud() const {
  const Impl& im = *impl_;
  PointCloud pc;
  auto pos = im.canon.ToHost();
  if (!pos.ok()) return pos.status();
  auto nor = im.normal.ToHost();
  if (!nor.ok()) return nor.status();
  std::vector<Float3> b[3];
  for (int k = 0; k < 3; ++k) {
    auto e = im.band[k].ToHost();
    if (!e.ok()) return e.status();
    b[k] = std::move(e).value();
  }
  auto cw = im.cweight.ToHost();
  if (!cw.ok()) return cw.status();
  auto tw = im.tweight.ToHost();
  if (!tw.ok()) return tw.status();
  const std::size_t n = im.n;
  pc.positions.resize(n);
  pc.normals.resize(n);
  pc.colors.resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    pc.positions[i] = Eigen::Vector3f((*pos)[i].x, (*pos)[i].y, (*pos)[i].z);
    Eigen::Vector3f nn((*nor)[i].x, (*nor)[i].y, (*nor)[i].z);
    const float len = nn.norm();
    pc.normals[i] = len > 0 ? Eigen::Vector3f(nn / len) : Eigen::Vector3f::UnitZ();
    const Float3 c = kernels::Add(kernels::Add(b[0][i], b[1][i]), b[2][i]);
    pc.colors[i] = Rgb8{kernels::ToByte(c.z), kernels::ToByte(c.y), kernels::ToByte(c.x)};
  }
  pc.scalars["tsdf_weight"] = std::move(tw).value();
  pc.scalars["color_weight"] = std::move(cw).value();
  return pc;
}

Status TemplateMap::ExportPly(const std::string& path, const io::PlyWriteOptions& options) const {
  auto pc = ToPointCloud();
  if (!pc.ok()) return pc.status();
  return io::WritePly(path, *pc, options);
}

Status TemplateMap::ExportMeshPly(const std::string& path, const CameraIntrinsics& K, const SE3& T_world_view,
                                  const io::PlyWriteOptions& options) const {
  auto r = Render(K, T_world_view);
  if (!r.ok()) return r.status();
  auto pc = ToPointCloud();
  if (!pc.ok()) return pc.status();
  // Vertices: the points seen in the view; faces: pixel quads whose four depths agree.
  const cv::Mat& idx = r->point_index;
  const cv::Mat& dep = r->depth_m;
  const float band = static_cast<float>(impl_->o.truncation_m);
  std::vector<int> remap(pc->size(), -1);
  PointCloud mesh;
  auto vertex = [&](int p) {
    if (remap[p] < 0) {
      remap[p] = static_cast<int>(mesh.positions.size());
      mesh.positions.push_back(pc->positions[p]);
      mesh.normals.push_back(pc->normals[p]);
      mesh.colors.push_back(pc->colors[p]);
    }
    return remap[p];
  };
  std::vector<io::Triangle> faces;
  for (int y = 0; y + 1 < idx.rows; ++y)
    for (int x = 0; x + 1 < idx.cols; ++x) {
      const int q[4] = {idx.at<int>(y, x), idx.at<int>(y, x + 1), idx.at<int>(y + 1, x), idx.at<int>(y + 1, x + 1)};
      const float d[4] = {dep.at<float>(y, x), dep.at<float>(y, x + 1), dep.at<float>(y + 1, x),
                          dep.at<float>(y + 1, x + 1)};
      auto tri = [&](int a, int b, int c) {
        if (q[a] < 0 || q[b] < 0 || q[c] < 0) return;
        if (q[a] == q[b] || q[b] == q[c] || q[a] == q[c]) return;
        const float lo = std::min({d[a], d[b], d[c]}), hi = std::max({d[a], d[b], d[c]});
        if (hi - lo > band) return;
        faces.push_back({vertex(q[a]), vertex(q[c]), vertex(q[b])});
      };
      tri(0, 1, 2);
      tri(1, 3, 2);
    }
  return io::WritePly(path, mesh, options, faces);
}

void TemplateMap::InvalidateSkinning() { impl_->skin_valid = false; }
void TemplateMap::Clear() {
  impl_->n = 0;
  for (Buffer<Float3>* b : {&impl_->canon, &impl_->normal, &impl_->band[0], &impl_->band[1], &impl_->band[2]})
    (void)b->Resize(0);
  for (Buffer<float>* b : {&impl_->cweight, &impl_->tweight, &impl_->radius}) (void)b->Resize(0);
  impl_->skin_valid = false;
  impl_->stats = {};
}

std::size_t TemplateMap::size() const { return impl_->n; }
std::size_t TemplateMap::capacity() const { return impl_->canon.capacity(); }
int TemplateMap::num_reallocations() const { return impl_->reallocs; }
const IntegrationStats& TemplateMap::last_stats() const { return impl_->stats; }
const TemplateMapOptions& TemplateMap::options() const { return impl_->o; }
const Context& TemplateMap::context() const { return impl_->ctx; }
const Buffer<Float3>& TemplateMap::canonical_positions() const { return impl_->canon; }
const Buffer<Float3>& TemplateMap::canonical_normals() const { return impl_->normal; }
const Buffer<Float3>& TemplateMap::color_band(int k) const { return impl_->band[std::clamp(k, 0, 2)]; }

// ---- sharpness ----------------------------------------------------------------------------------

Expected<double> GradientEnergy(const cv::Mat& image, const cv::Mat& mask) {
  if (image.empty()) return InvalidArgument("GradientEnergy: the image is empty");
  if (image.type() != CV_8UC3 && image.type() != CV_8UC1)
    return InvalidArgument("GradientEnergy: the image must be CV_8UC3 or CV_8UC1, got type " +
                           std::to_string(image.type()));
  if (!mask.empty() && (mask.type() != CV_8UC1 || mask.size() != image.size()))
    return InvalidArgument("GradientEnergy: the mask must be CV_8UC1 of the image's size");
  cv::Mat grey;
  if (image.channels() == 3)
    cv::cvtColor(image, grey, cv::COLOR_BGR2GRAY);
  else
    grey = image;
  cv::Mat g;
  grey.convertTo(g, CV_32F);
  cv::Mat gx, gy;
  cv::Sobel(g, gx, CV_32F, 1, 0, 3);
  cv::Sobel(g, gy, CV_32F, 0, 1, 3);
  cv::Mat m = mask.empty() ? cv::Mat(image.size(), CV_8UC1, cv::Scalar(255)) : (mask != 0);
  cv::Mat me;
  cv::erode(m, me, cv::Mat::ones(3, 3, CV_8U), cv::Point(-1, -1), 1, cv::BORDER_CONSTANT, cv::Scalar(0));
  double sum = 0;
  std::size_t count = 0;
  for (int y = 0; y < g.rows; ++y)
    for (int x = 0; x < g.cols; ++x)
      if (me.at<std::uint8_t>(y, x)) {
        const float a = gx.at<float>(y, x), b = gy.at<float>(y, x);
        sum += static_cast<double>(a) * a + static_cast<double>(b) * b;
        ++count;
      }
  if (count == 0) return InvalidArgument("GradientEnergy: the mask (eroded by one pixel) is empty");
  return sum / static_cast<double>(count);
}

}  // namespace nrslam
