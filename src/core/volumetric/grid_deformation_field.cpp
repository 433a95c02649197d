#include "nrslam/volumetric/grid_deformation_field.hpp"

#include <algorithm>
#include <cmath>

#include "backends/nonrigid_ops.hpp"
#include "validate.hpp"
#include "volumetric/grid_field_impl.hpp"

namespace nrslam {

Status GridDeformationFieldOptions::Validate() const {
  constexpr const char* kOwner = "GridDeformationFieldOptions";
  NRSLAM_OPTION_FINITE(kOwner, spacing);
  NRSLAM_OPTION_GT(kOwner, spacing, 0);
  if (!bounds_min.allFinite() || !bounds_max.allFinite())
    return InvalidArgument("GridDeformationFieldOptions.bounds_min/bounds_max: must be finite");
  for (int a = 0; a < 3; ++a)
    if (!(bounds_max[a] > bounds_min[a]))
      return InvalidArgument("GridDeformationFieldOptions.bounds_max[" + std::to_string(a) + "] = " +
                             std::to_string(bounds_max[a]) + ": must be > bounds_min[" + std::to_string(a) +
                             "] = " + std::to_string(bounds_min[a]));
  NRSLAM_OPTION_GE(kOwner, max_lattice_points, 8);
  NRSLAM_OPTION_FINITE(kOwner, insertion_distance);
  NRSLAM_OPTION_GE(kOwner, insertion_distance, 0);
  NRSLAM_OPTION_FINITE(kOwner, extrapolation_radius);
  NRSLAM_OPTION_GE(kOwner, extrapolation_radius, 0);
  // Lattice size.
  double total = 1;
  for (int a = 0; a < 3; ++a) {
    const double n = std::floor((bounds_max[a] - bounds_min[a]) / spacing) + 2;
    if (n > 2e9) return InvalidArgument("GridDeformationFieldOptions: the lattice is too large along axis " + std::to_string(a));
    total *= n;
  }
  if (total > static_cast<double>(max_lattice_points))
    return InvalidArgument("GridDeformationFieldOptions: the bounds at spacing " + std::to_string(spacing) + " m need " +
                           std::to_string(static_cast<long long>(total)) + " lattice points, more than max_lattice_points = " +
                           std::to_string(max_lattice_points));
  return Status::Ok();
}

// ---- Impl --------------------------------------------------------------------------------------

kernels::GridView GridDeformationField::Impl::HostView() const {
  kernels::GridView g;
  g.index = index.data();
  g.nx = nx;
  g.ny = ny;
  g.nz = nz;
  g.ox = static_cast<float>(options.bounds_min.x());
  g.oy = static_cast<float>(options.bounds_min.y());
  g.oz = static_cast<float>(options.bounds_min.z());
  g.spacing = static_cast<float>(options.spacing);
  g.inv_spacing = static_cast<float>(1.0 / options.spacing);
  g.rest = rest.data();
  g.pos = pos.data();
  g.rot = rot.data();
  const Eigen::Matrix3d R = global.rotation_matrix();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) g.R[3 * r + c] = static_cast<float>(R(r, c));
  for (int i = 0; i < 3; ++i) g.t[i] = static_cast<float>(global.translation()[i]);
  return g;
}

kernels::GridView GridDeformationField::Impl::View() const {
  kernels::GridView g = HostView();
  if (ctx.is_cuda()) {
    g.index = d_index.data();
    g.rest = d_rest.data();
    g.pos = d_pos.data();
    g.rot = d_rot.data();
  }
  return g;
}

Status GridDeformationField::Impl::UploadAll() {
  if (!ctx.is_cuda()) return Status::Ok();
  NRSLAM_RETURN_IF_ERROR(d_index.Upload(index));
  NRSLAM_RETURN_IF_ERROR(d_rest.Upload(rest));
  return UploadState();
}

Status GridDeformationField::Impl::UploadState() {
  if (!ctx.is_cuda()) return Status::Ok();
  NRSLAM_RETURN_IF_ERROR(d_pos.Upload(pos));
  return d_rot.Upload(rot);
}

// ---- construction ------------------------------------------------------------------------------

GridDeformationField::GridDeformationField() = default;
GridDeformationField::~GridDeformationField() = default;
GridDeformationField::GridDeformationField(GridDeformationField&&) noexcept = default;
GridDeformationField& GridDeformationField::operator=(GridDeformationField&&) noexcept = default;

Expected<GridDeformationField> GridDeformationField::Create(const Context& ctx, const GridDeformationFieldOptions& options) {
  if (!ctx.valid()) return InvalidArgument("GridDeformationField::Create: invalid (empty) Context");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  GridDeformationField f;
  f.impl_ = std::make_unique<Impl>();
  Impl& m = *f.impl_;
  m.ctx = ctx;
  m.options = options;
  m.nx = static_cast<int>(std::floor((options.bounds_max.x() - options.bounds_min.x()) / options.spacing)) + 2;
  m.ny = static_cast<int>(std::floor((options.bounds_max.y() - options.bounds_min.y()) / options.spacing)) + 2;
  m.nz = static_cast<int>(std::floor((options.bounds_max.z() - options.bounds_min.z()) / options.spacing)) + 2;
  try {
    m.index.assign(static_cast<std::size_t>(m.nx) * m.ny * m.nz, -1);
  } catch (const std::bad_alloc&) {
    return Status(StatusCode::kOutOfMemory, "GridDeformationField::Create: index volume allocation failed");
  }
  if (ctx.is_cuda()) {
    auto make = [&](auto& buf) -> Status {
      using B = std::decay_t<decltype(buf)>;
      auto b = B::Create(ctx, 0);
      if (!b.ok()) return b.status();
      buf = std::move(b).value();
      return Status::Ok();
    };
    NRSLAM_RETURN_IF_ERROR(make(m.d_index));
    NRSLAM_RETURN_IF_ERROR(make(m.d_rest));
    NRSLAM_RETURN_IF_ERROR(make(m.d_pos));
    NRSLAM_RETURN_IF_ERROR(make(m.d_rot));
    NRSLAM_RETURN_IF_ERROR(m.UploadAll());
  }
  return f;
}

GridDeformationField::Impl& GridDeformationField::impl() { return *impl_; }
const GridDeformationField::Impl& GridDeformationField::impl() const { return *impl_; }

// ---- apply -------------------------------------------------------------------------------------

namespace {
template <typename T>
bool OnBackend(const Buffer<T>& b, const Context& ctx) {
  return b.has_context() && b.memory() == (ctx.is_cuda() ? MemoryKind::kCuda : MemoryKind::kHost);
}
template <typename T>
Status PrepareOut(Buffer<T>& b, const Context& ctx, std::size_t n) {
  if (!b.has_context()) {
    auto c = Buffer<T>::Create(ctx, n);
    if (!c.ok()) return c.status();
    b = std::move(c).value();
    return Status::Ok();
  }
  return b.Resize(n);
}
}  // namespace

Status GridDeformationField::Apply(const Buffer<Float3>& points, Buffer<Float3>& out, const Buffer<Float3>* normals,
                                   Buffer<Float3>* out_normals) const {
  if (!impl_) return FailedPrecondition("GridDeformationField::Apply: empty (moved-from) field");
  const Impl& m = *impl_;
  const char* kWhere = "GridDeformationField::Apply: ";
  if (!OnBackend(points, m.ctx)) return InvalidArgument(std::string(kWhere) + "points are not in the field's backend memory");
  if (&points == &out) return InvalidArgument(std::string(kWhere) + "out may not alias points");
  if (out.has_context() && !OnBackend(out, m.ctx))
    return InvalidArgument(std::string(kWhere) + "out is not in the field's backend memory");
  if ((normals == nullptr) != (out_normals == nullptr))
    return InvalidArgument(std::string(kWhere) + "normals and out_normals must both be given or both be null");
  if (normals) {
    if (!OnBackend(*normals, m.ctx)) return InvalidArgument(std::string(kWhere) + "normals are not in the field's backend memory");
    if (normals->size() != points.size())
      return InvalidArgument(std::string(kWhere) + std::to_string(normals->size()) + " normals for " +
                             std::to_string(points.size()) + " points");
    if (normals == out_normals) return InvalidArgument(std::string(kWhere) + "out_normals may not alias normals");
    if (out_normals->has_context() && !OnBackend(*out_normals, m.ctx))
      return InvalidArgument(std::string(kWhere) + "out_normals is not in the field's backend memory");
  }
  const std::size_t n = points.size();
  NRSLAM_RETURN_IF_ERROR(PrepareOut(out, m.ctx, n));
  if (normals) NRSLAM_RETURN_IF_ERROR(PrepareOut(*out_normals, m.ctx, n));
  m.stats = {};
  m.stats.points = n;
  if (n == 0) return Status::Ok();
  std::int64_t counts[2] = {0, 0}, first_bad = -1;
  NRSLAM_RETURN_IF_ERROR(NRSLAM_NONRIGID_DISPATCH(m.ctx, FieldApply, m.View(), points.data(),
                                                  normals ? normals->data() : nullptr, static_cast<std::int64_t>(n),
                                                  out.data(), out_normals ? out_normals->data() : nullptr, counts,
                                                  &first_bad));
  if (first_bad >= 0)
    return InvalidArgument(std::string(kWhere) + "point " + std::to_string(first_bad) + " has non-finite coordinates");
  m.stats.partial = static_cast<std::size_t>(counts[0]);
  m.stats.uncovered = static_cast<std::size_t>(counts[1]);
  return Status::Ok();
}

Expected<std::vector<Eigen::Vector3f>> GridDeformationField::ApplyHost(std::span<const Eigen::Vector3f> points,
                                                                      std::vector<Eigen::Vector3f>* out_normals,
                                                                      std::span<const Eigen::Vector3f> normals) const {
  if (!impl_) return FailedPrecondition("GridDeformationField::ApplyHost: empty (moved-from) field");
  if (out_normals && normals.size() != points.size())
    return InvalidArgument("GridDeformationField::ApplyHost: " + std::to_string(normals.size()) + " normals for " +
                           std::to_string(points.size()) + " points");
  const Context& ctx = impl_->ctx;
  auto as_f3 = [](std::span<const Eigen::Vector3f> v) {
    return std::span<const Float3>(reinterpret_cast<const Float3*>(v.data()), v.size());
  };
  auto pb = Buffer<Float3>::FromHost(ctx, as_f3(points));
  if (!pb.ok()) return pb.status();
  Buffer<Float3> out, out_n;
  if (out_normals) {
    auto nb = Buffer<Float3>::FromHost(ctx, as_f3(normals));
    if (!nb.ok()) return nb.status();
    NRSLAM_RETURN_IF_ERROR(Apply(*pb, out, &*nb, &out_n));
    out_normals->resize(points.size());
    NRSLAM_RETURN_IF_ERROR(out_n.Download(std::span<Float3>(reinterpret_cast<Float3*>(out_normals->data()), points.size())));
  } else {
    NRSLAM_RETURN_IF_ERROR(Apply(*pb, out));
  }
  std::vector<Eigen::Vector3f> res(points.size());
  NRSLAM_RETURN_IF_ERROR(out.Download(std::span<Float3>(reinterpret_cast<Float3*>(res.data()), res.size())));
  return res;
}

const GridApplyStats& GridDeformationField::last_apply_stats() const { return impl_->stats; }

// ---- insertion ---------------------------------------------------------------------------------

namespace {

Expected<GridInsertStats> Insert(GridDeformationField::Impl& m, std::span<const Eigen::Vector3f> points, bool distance_rule) {
  for (std::size_t i = 0; i < points.size(); ++i)
    if (!points[i].allFinite())
      return InvalidArgument("GridDeformationField::InsertNodes: point " + std::to_string(i) + " has non-finite coordinates");
  GridInsertStats st;
  const int first_new = static_cast<int>(m.rest.size());
  const double s = m.options.spacing;
  const Eigen::Vector3d o = m.options.bounds_min;
  const double k2 = m.options.insertion_distance * m.options.insertion_distance;
  bool have_last = false;
  Eigen::Vector3f last = Eigen::Vector3f::Zero();
  for (const Eigen::Vector3f& p : points) {
    const Eigen::Vector3d f = (p.cast<double>() - o) / s;
    if (!(f.minCoeff() >= 0)) {
      ++st.outside;
      continue;
    }
    int c[3] = {static_cast<int>(std::floor(f.x())), static_cast<int>(std::floor(f.y())), static_cast<int>(std::floor(f.z()))};
    const int n[3] = {m.nx, m.ny, m.nz};
    bool out = false;
    for (int a = 0; a < 3; ++a) {
      if (c[a] > n[a] - 1) out = true;
      if (c[a] == n[a] - 1) c[a] = n[a] - 2;
    }
    if (out) {
      ++st.outside;
      continue;
    }
    bool trigger = !distance_rule || !have_last || (p - last).squaredNorm() > k2;
    bool complete = true;
    if (!trigger || m.options.fill_cells) {
      for (int q = 0; q < 8 && complete; ++q)
        complete = m.index[static_cast<std::size_t>(m.Linear(c[0] + (q & 1), c[1] + ((q >> 1) & 1), c[2] + ((q >> 2) & 1)))] >= 0;
      if (!complete && m.options.fill_cells) trigger = true;
    }
    if (!trigger) continue;
    ++st.trigger_points;
    have_last = true;
    last = p;
    for (int q = 0; q < 8; ++q) {
      const int x = c[0] + (q & 1), y = c[1] + ((q >> 1) & 1), z = c[2] + ((q >> 2) & 1);
      std::int32_t& slot = m.index[static_cast<std::size_t>(m.Linear(x, y, z))];
      if (slot >= 0) continue;
      slot = static_cast<std::int32_t>(m.rest.size());
      const Float3 g = m.RestOf(x, y, z);
      m.rest.push_back(g);
      m.pos.push_back(g);
      m.rot.push_back(Quat4{});
      m.coords.emplace_back(x, y, z);
      ++st.inserted;
    }
  }
  // Extrapolate the new nodes from the nodes that were active before this call.
  const double reach = m.options.extrapolation_reach();
  const int ring = static_cast<int>(std::ceil(reach / s));
  const double inv2s2 = 1.0 / (2.0 * s * s);
  for (int j = first_new; j < static_cast<int>(m.rest.size()); ++j) {
    const Eigen::Vector3i cj = m.coords[static_cast<std::size_t>(j)];
    const Eigen::Vector3d gj(m.rest[j].x, m.rest[j].y, m.rest[j].z);
    Eigen::Vector3d tsum = Eigen::Vector3d::Zero();
    Eigen::Vector4d qsum = Eigen::Vector4d::Zero();
    double wsum = 0;
    Eigen::Vector4d qref = Eigen::Vector4d::Zero();
    bool have_ref = false;
    for (int dz = -ring; dz <= ring; ++dz)
      for (int dy = -ring; dy <= ring; ++dy)
        for (int dx = -ring; dx <= ring; ++dx) {
          const int x = cj.x() + dx, y = cj.y() + dy, z = cj.z() + dz;
          if (x < 0 || y < 0 || z < 0 || x >= m.nx || y >= m.ny || z >= m.nz) continue;
          const std::int32_t k = m.index[static_cast<std::size_t>(m.Linear(x, y, z))];
          if (k < 0 || k >= first_new) continue;
          const Eigen::Vector3d gk(m.rest[k].x, m.rest[k].y, m.rest[k].z);
          const double d2 = (gj - gk).squaredNorm();
          if (d2 > reach * reach) continue;
          const double w = std::exp(-d2 * inv2s2);
          const Quat4& qk = m.rot[k];
          const Eigen::Quaterniond Q(qk.w, qk.x, qk.y, qk.z);
          const Eigen::Vector3d tk(m.pos[k].x, m.pos[k].y, m.pos[k].z);
          tsum += w * (tk + Q * (gj - gk));
          Eigen::Vector4d qv(qk.w, qk.x, qk.y, qk.z);
          if (!have_ref) {
            qref = qv;
            have_ref = true;
          } else if (qv.dot(qref) < 0) {
            qv = -qv;
          }
          qsum += w * qv;
          wsum += w;
        }
    if (wsum > 0) {
      const Eigen::Vector3d t = tsum / wsum;
      m.pos[j] = {static_cast<float>(t.x()), static_cast<float>(t.y()), static_cast<float>(t.z())};
      const Eigen::Vector4d q = qsum.normalized();
      m.rot[j] = {static_cast<float>(q[0]), static_cast<float>(q[1]), static_cast<float>(q[2]), static_cast<float>(q[3])};
      ++st.extrapolated;
    }
  }
  if (st.inserted > 0) {
    ++m.topology_version;
    NRSLAM_RETURN_IF_ERROR(m.UploadAll());
  }
  return st;
}

}  // namespace

Expected<GridInsertStats> GridDeformationField::InsertNodes(std::span<const Eigen::Vector3f> points) {
  if (!impl_) return FailedPrecondition("GridDeformationField::InsertNodes: empty (moved-from) field");
  return Insert(*impl_, points, true);
}
Expected<GridInsertStats> GridDeformationField::ActivateCells(std::span<const Eigen::Vector3f> points) {
  if (!impl_) return FailedPrecondition("GridDeformationField::ActivateCells: empty (moved-from) field");
  return Insert(*impl_, points, false);
}

// ---- accessors ---------------------------------------------------------------------------------

const SE3& GridDeformationField::global_motion() const { return impl_->global; }
void GridDeformationField::SetGlobalMotion(const SE3& T) { impl_->global = T; }
void GridDeformationField::ComposeGlobalMotion(const SE3& delta) { impl_->global = delta * impl_->global; }
int GridDeformationField::num_nodes() const { return impl_ ? static_cast<int>(impl_->rest.size()) : 0; }
const Context& GridDeformationField::context() const { return impl_->ctx; }
const GridDeformationFieldOptions& GridDeformationField::options() const { return impl_->options; }
Eigen::Vector3i GridDeformationField::lattice_size() const { return {impl_->nx, impl_->ny, impl_->nz}; }
const std::vector<Float3>& GridDeformationField::rest_positions() const { return impl_->rest; }
const std::vector<Float3>& GridDeformationField::positions() const { return impl_->pos; }
const std::vector<Quat4>& GridDeformationField::rotations() const { return impl_->rot; }
const std::vector<Eigen::Vector3i>& GridDeformationField::lattice_coords() const { return impl_->coords; }

int GridDeformationField::NodeAt(const Eigen::Vector3i& c) const {
  const Impl& m = *impl_;
  if (c.x() < 0 || c.y() < 0 || c.z() < 0 || c.x() >= m.nx || c.y() >= m.ny || c.z() >= m.nz) return -1;
  return m.index[static_cast<std::size_t>(m.Linear(c.x(), c.y(), c.z()))];
}

Status GridDeformationField::SetNodeState(std::span<const Float3> positions, std::span<const Quat4> rotations) {
  if (!impl_) return FailedPrecondition("GridDeformationField::SetNodeState: empty (moved-from) field");
  Impl& m = *impl_;
  if (positions.size() != m.rest.size() || rotations.size() != m.rest.size())
    return InvalidArgument("GridDeformationField::SetNodeState: " + std::to_string(positions.size()) + " positions and " +
                           std::to_string(rotations.size()) + " rotations for " + std::to_string(m.rest.size()) + " nodes");
  for (std::size_t i = 0; i < positions.size(); ++i) {
    const Quat4& q = rotations[i];
    if (!kernels::Finite3(positions[i]) || !kernels::IsFinite(q.w) || !kernels::IsFinite(q.x) || !kernels::IsFinite(q.y) ||
        !kernels::IsFinite(q.z) || !(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z > 1e-12f))
      return InvalidArgument("GridDeformationField::SetNodeState: node " + std::to_string(i) +
                             " has a non-finite position or a non-finite / zero rotation");
  }
  m.pos.assign(positions.begin(), positions.end());
  m.rot.resize(rotations.size());
  for (std::size_t i = 0; i < rotations.size(); ++i) m.rot[i] = kernels::QuatNormalize(rotations[i]);
  return m.UploadState();
}

Status GridDeformationField::ResetToRest() {
  if (!impl_) return FailedPrecondition("GridDeformationField::ResetToRest: empty (moved-from) field");
  impl_->pos = impl_->rest;
  std::fill(impl_->rot.begin(), impl_->rot.end(), Quat4{});
  return impl_->UploadState();
}

}  // namespace nrslam
