#include "nrslam/volumetric/projective_icp.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <cmath>

#include "backends/nonrigid_ops.hpp"
#include "validate.hpp"

namespace nrslam {

Status ProjectiveIcpOptions::Validate() const {
  constexpr const char* kOwner = "ProjectiveIcpOptions";
  NRSLAM_OPTION_GE(kOwner, levels, 1);
  NRSLAM_OPTION_LE(kOwner, levels, 5);
  if (!iterations.empty() && static_cast<int>(iterations.size()) != levels)
    return InvalidArgument("ProjectiveIcpOptions.iterations has " + std::to_string(iterations.size()) +
                           " entries: must be empty or one per level (" + std::to_string(levels) + ")");
  for (std::size_t i = 0; i < iterations.size(); ++i)
    if (iterations[i] < 1)
      return InvalidArgument("ProjectiveIcpOptions.iterations[" + std::to_string(i) + "] = " + std::to_string(iterations[i]) +
                             ": must be >= 1");
  NRSLAM_OPTION_FINITE(kOwner, max_distance);
  NRSLAM_OPTION_GT(kOwner, max_distance, 0);
  NRSLAM_OPTION_GT(kOwner, max_view_angle_deg, 0);
  NRSLAM_OPTION_LE(kOwner, max_view_angle_deg, 90);
  NRSLAM_OPTION_GE(kOwner, min_depth, 0);
  NRSLAM_CHECK_OPTION(kOwner, max_depth, max_depth > min_depth, "> min_depth");
  NRSLAM_OPTION_GE(kOwner, stop_rotation, 0);
  NRSLAM_OPTION_GE(kOwner, stop_translation, 0);
  NRSLAM_OPTION_GE(kOwner, min_inliers, 6);
  return Status::Ok();
}

std::vector<int> ProjectiveIcpOptions::iterations_per_level() const {
  if (!iterations.empty()) return iterations;
  const int defaults[3] = {6, 4, 3};
  std::vector<int> it;
  for (int l = 0; l < levels; ++l) it.push_back(l < 3 ? defaults[l + std::max(0, 3 - levels)] : 3);
  // levels > 3: pad at the coarse end.
  if (levels > 3) {
    it.assign(static_cast<std::size_t>(levels), 3);
    it[static_cast<std::size_t>(levels - 3)] = 6;
    it[static_cast<std::size_t>(levels - 2)] = 4;
  }
  return it;
}

Expected<ProjectiveIcp> ProjectiveIcp::Create(const Context& ctx, const ProjectiveIcpOptions& options) {
  if (!ctx.valid()) return InvalidArgument("ProjectiveIcp::Create: invalid (empty) Context");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  ProjectiveIcp icp;
  icp.ctx_ = ctx;
  icp.options_ = options;
  return icp;
}

namespace {
template <typename T>
bool OnBackend(const Buffer<T>& b, const Context& ctx) {
  return b.has_context() && b.memory() == (ctx.is_cuda() ? MemoryKind::kCuda : MemoryKind::kHost);
}

void PoseToArrays(const SE3& T, float* R, float* t) {
  const Eigen::Matrix3d M = T.rotation_matrix();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) R[3 * r + c] = static_cast<float>(M(r, c));
  for (int i = 0; i < 3; ++i) t[i] = static_cast<float>(T.translation()[i]);
}

bool PoseFinite(const SE3& T) { return T.rotation().coeffs().allFinite() && T.translation().allFinite(); }
}  // namespace

Expected<IcpResult> ProjectiveIcp::Align(const Buffer<Float3>& points, const Buffer<Float3>& normals,
                                         const Buffer<float>& depth, const CameraIntrinsics& intrinsics,
                                         const SE3& guess) const {
  const char* kWhere = "ProjectiveIcp::Align: ";
  NRSLAM_RETURN_IF_ERROR(intrinsics.Validate());
  if (!OnBackend(points, ctx_) || !OnBackend(normals, ctx_) || !OnBackend(depth, ctx_))
    return InvalidArgument(std::string(kWhere) + "points, normals and depth must be in the context's backend memory");
  if (normals.size() != points.size())
    return InvalidArgument(std::string(kWhere) + std::to_string(normals.size()) + " normals for " +
                           std::to_string(points.size()) + " points");
  const std::size_t npix = static_cast<std::size_t>(intrinsics.width) * intrinsics.height;
  if (depth.size() != npix)
    return InvalidArgument(std::string(kWhere) + "depth has " + std::to_string(depth.size()) + " values, the intrinsics " +
                           std::to_string(intrinsics.width) + "x" + std::to_string(intrinsics.height) + " need " +
                           std::to_string(npix));
  if (!PoseFinite(guess)) return InvalidArgument(std::string(kWhere) + "the pose guess is not finite");
  if (points.empty()) return Status(StatusCode::kNotConverged, std::string(kWhere) + "no model points");

  const int L = options_.levels;
  // Pyramid: level 0 = the input.
  std::vector<Buffer<float>> pyr;
  std::vector<kernels::DepthView> views(static_cast<std::size_t>(L));
  {
    kernels::DepthView v;
    v.depth = depth.data();
    v.width = intrinsics.width;
    v.height = intrinsics.height;
    v.fx = static_cast<float>(intrinsics.fx);
    v.fy = static_cast<float>(intrinsics.fy);
    v.cx = static_cast<float>(intrinsics.cx);
    v.cy = static_cast<float>(intrinsics.cy);
    v.min_depth = static_cast<float>(options_.min_depth);
    v.max_depth = static_cast<float>(options_.max_depth);
    views[0] = v;
  }
  for (int l = 1; l < L; ++l) {
    const kernels::DepthView& s = views[static_cast<std::size_t>(l - 1)];
    kernels::DepthView d = s;
    d.width = (s.width + 1) / 2;
    d.height = (s.height + 1) / 2;
    d.fx = s.fx * 0.5f;
    d.fy = s.fy * 0.5f;
    d.cx = (s.cx + 0.5f) * 0.5f - 0.5f;
    d.cy = (s.cy + 0.5f) * 0.5f - 0.5f;
    auto b = Buffer<float>::Create(ctx_, static_cast<std::size_t>(d.width) * d.height);
    if (!b.ok()) return b.status();
    NRSLAM_RETURN_IF_ERROR(NRSLAM_NONRIGID_DISPATCH(ctx_, Downsample, s.depth, s.width, s.height, b->data(), d.width,
                                                    d.height, d.min_depth, d.max_depth,
                                                    static_cast<float>(0.02 * (1 << l))));
    d.depth = b->data();
    pyr.push_back(std::move(b).value());
    views[static_cast<std::size_t>(l)] = d;
  }

  const std::vector<int> iters = options_.iterations_per_level();
  IcpResult res;
  SE3 T = guess;
  const float cos_view = static_cast<float>(std::cos(options_.max_view_angle_deg * M_PI / 180.0));
  for (int li = 0; li < L; ++li) {
    const int l = L - 1 - li;  // coarsest first
    kernels::IcpArgs a;
    a.depth = views[static_cast<std::size_t>(l)];
    a.points = points.data();
    a.normals = normals.data();
    a.num_points = static_cast<std::int64_t>(points.size());
    a.stride = 1 << (2 * l);
    a.max_distance = static_cast<float>(options_.max_distance * (1 << l));
    a.cos_max_view = cos_view;
    int last_inliers = 0;
    bool level_converged = false;
    for (int it = 0; it < iters[static_cast<std::size_t>(li)]; ++it) {
      PoseToArrays(T, a.R, a.t);
      double s[kernels::kIcpSums] = {};
      NRSLAM_RETURN_IF_ERROR(NRSLAM_NONRIGID_DISPATCH(ctx_, IcpReduce, a, s));
      ++res.iterations;
      const int count = static_cast<int>(s[28]);
      last_inliers = count;
      if (count < 6) break;
      Eigen::Matrix<double, 6, 6> H;
      Eigen::Matrix<double, 6, 1> b;
      int k = 0;
      for (int i = 0; i < 6; ++i)
        for (int j = i; j < 6; ++j) H(i, j) = H(j, i) = s[k++];
      for (int i = 0; i < 6; ++i) b[i] = s[21 + i];
      res.rms = std::sqrt(s[27] / count);
      // Degenerate geometry (a plane, a cylinder): the weak directions are damped, so they stay at
      // the guess, and the result says so.
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 6, 6>> es(H);
      const auto ev = es.eigenvalues();
      if (!(ev[5] > 0)) break;
      if (!(ev[0] > 1e-6 * ev[5])) {
        res.degenerate = true;
        H += 1e-6 * ev[5] * Eigen::Matrix<double, 6, 6>::Identity();
      }
      const Eigen::Matrix<double, 6, 1> xi = H.ldlt().solve(-b);
      if (!xi.allFinite()) break;
      const Eigen::Vector3d w = xi.tail<3>();
      const double th = w.norm();
      const Eigen::Quaterniond dq = th < 1e-12 ? Eigen::Quaterniond::Identity()
                                               : Eigen::Quaterniond(Eigen::AngleAxisd(th, w / th));
      T = SE3(dq, Eigen::Vector3d(xi.head<3>())) * T;
      if (xi.tail<3>().norm() < options_.stop_rotation && xi.head<3>().norm() < options_.stop_translation) {
        level_converged = true;
        break;
      }
    }
    res.inliers_per_level.push_back(last_inliers);
    if (l == 0) {
      // Final statistics at the final pose.
      PoseToArrays(T, a.R, a.t);
      double s[kernels::kIcpSums] = {};
      NRSLAM_RETURN_IF_ERROR(NRSLAM_NONRIGID_DISPATCH(ctx_, IcpReduce, a, s));
      res.inliers = static_cast<int>(s[28]);
      res.rms = res.inliers > 0 ? std::sqrt(s[27] / res.inliers) : 0.0;
      res.converged = level_converged;
      res.inliers_per_level.back() = res.inliers;
    }
  }
  if (res.inliers < options_.min_inliers)
    return Status(StatusCode::kNotConverged, std::string(kWhere) + "only " + std::to_string(res.inliers) +
                                                 " point pairs at the finest level (min_inliers = " +
                                                 std::to_string(options_.min_inliers) + ")");
  res.pose = T;
  return res;
}

}  // namespace nrslam
