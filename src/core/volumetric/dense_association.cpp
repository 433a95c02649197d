#include "nrslam/volumetric/dense_association.hpp"

#include <cmath>

#include "backends/nonrigid_ops.hpp"
#include "validate.hpp"

namespace nrslam {

Status DenseAssociationOptions::Validate() const {
  constexpr const char* kOwner = "DenseAssociationOptions";
  NRSLAM_OPTION_FINITE(kOwner, max_distance);
  NRSLAM_OPTION_GT(kOwner, max_distance, 0);
  NRSLAM_OPTION_GT(kOwner, max_normal_angle_deg, 0);
  NRSLAM_OPTION_LE(kOwner, max_normal_angle_deg, 180);
  NRSLAM_OPTION_GT(kOwner, max_view_angle_deg, 0);
  NRSLAM_OPTION_LE(kOwner, max_view_angle_deg, 90);
  NRSLAM_OPTION_GE(kOwner, min_depth, 0);
  NRSLAM_CHECK_OPTION(kOwner, max_depth, max_depth > min_depth, "> min_depth");
  NRSLAM_OPTION_FINITE(kOwner, max_depth_jump);
  NRSLAM_OPTION_GT(kOwner, max_depth_jump, 0);
  return Status::Ok();
}

Expected<DenseAssociation> DenseAssociation::Create(const Context& ctx, const DenseAssociationOptions& options) {
  if (!ctx.valid()) return InvalidArgument("DenseAssociation::Create: invalid (empty) Context");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  DenseAssociation d;
  d.ctx_ = ctx;
  d.options_ = options;
  return d;
}

namespace {
template <typename T>
bool OnBackend(const Buffer<T>& b, const Context& ctx) {
  return b.has_context() && b.memory() == (ctx.is_cuda() ? MemoryKind::kCuda : MemoryKind::kHost);
}
}  // namespace

Expected<DenseAssociationStats> DenseAssociation::Associate(const Buffer<Float3>& points, const Buffer<Float3>& normals,
                                                            const Buffer<float>& depth, const CameraIntrinsics& intrinsics,
                                                            const SE3& pose, Buffer<DenseMatch>& out) const {
  const char* kWhere = "DenseAssociation::Associate: ";
  NRSLAM_RETURN_IF_ERROR(intrinsics.Validate());
  if (!OnBackend(points, ctx_) || !OnBackend(normals, ctx_) || !OnBackend(depth, ctx_))
    return InvalidArgument(std::string(kWhere) + "points, normals and depth must be in the context's backend memory");
  if (out.has_context() && !OnBackend(out, ctx_))
    return InvalidArgument(std::string(kWhere) + "out is not in the context's backend memory");
  if (normals.size() != points.size())
    return InvalidArgument(std::string(kWhere) + std::to_string(normals.size()) + " normals for " +
                           std::to_string(points.size()) + " points");
  const std::size_t npix = static_cast<std::size_t>(intrinsics.width) * intrinsics.height;
  if (depth.size() != npix)
    return InvalidArgument(std::string(kWhere) + "depth has " + std::to_string(depth.size()) + " values, the intrinsics need " +
                           std::to_string(npix));
  if (!pose.rotation().coeffs().allFinite() || !pose.translation().allFinite())
    return InvalidArgument(std::string(kWhere) + "the pose is not finite");
  if (!out.has_context()) {
    auto b = Buffer<DenseMatch>::Create(ctx_, points.size());
    if (!b.ok()) return b.status();
    out = std::move(b).value();
  } else {
    NRSLAM_RETURN_IF_ERROR(out.Resize(points.size()));
  }
  DenseAssociationStats st;
  st.samples = points.size();
  if (points.empty()) return st;
  kernels::AssocArgs a;
  a.depth.depth = depth.data();
  a.depth.width = intrinsics.width;
  a.depth.height = intrinsics.height;
  a.depth.fx = static_cast<float>(intrinsics.fx);
  a.depth.fy = static_cast<float>(intrinsics.fy);
  a.depth.cx = static_cast<float>(intrinsics.cx);
  a.depth.cy = static_cast<float>(intrinsics.cy);
  a.depth.min_depth = static_cast<float>(options_.min_depth);
  a.depth.max_depth = static_cast<float>(options_.max_depth);
  a.points = points.data();
  a.normals = normals.data();
  a.num_points = static_cast<std::int64_t>(points.size());
  const Eigen::Matrix3d R = pose.rotation_matrix();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) a.R[3 * r + c] = static_cast<float>(R(r, c));
  for (int i = 0; i < 3; ++i) a.t[i] = static_cast<float>(pose.translation()[i]);
  a.max_distance = static_cast<float>(options_.max_distance);
  a.cos_max_normal = static_cast<float>(std::cos(options_.max_normal_angle_deg * M_PI / 180.0));
  a.cos_max_view = static_cast<float>(std::cos(options_.max_view_angle_deg * M_PI / 180.0));
  a.max_jump = static_cast<float>(options_.max_depth_jump);
  a.confidence = options_.confidence;
  a.out = out.data();
  std::int64_t c[5] = {};
  NRSLAM_RETURN_IF_ERROR(NRSLAM_NONRIGID_DISPATCH(ctx_, Associate, a, c));
  st.kept = static_cast<std::size_t>(c[0]);
  st.no_depth = static_cast<std::size_t>(c[1]);
  st.rejected_distance = static_cast<std::size_t>(c[2]);
  st.rejected_normal = static_cast<std::size_t>(c[3]);
  st.rejected_view = static_cast<std::size_t>(c[4]);
  return st;
}

}  // namespace nrslam
