// The canonical TSDF volume: options, frame checks, dispatch to the backends, mesh assembly.
#include "nrslam/volumetric/tsdf_volume.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <set>

#include "backends/volume_ops.hpp"
#include "kernels/tsdf_kernels.hpp"
#include "nrslam/volumetric/temperature.hpp"
#include "validate.hpp"

namespace nrslam {
namespace {

bool ValidChannelName(const std::string& name) {
  if (name.empty()) return false;
  for (char c : name)
    if (!((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_')) return false;
  static const char* const kReserved[] = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha"};
  for (const char* r : kReserved)
    if (name == r) return false;
  return true;
}

// Backend dispatch.
#if NRSLAM_WITH_CUDA
#define NRSLAM_VOLUME_DISPATCH(ctx, fn, ...) \
  ((ctx).is_cuda() ? backends::cuda::fn(__VA_ARGS__) : backends::cpu::fn(__VA_ARGS__))
#else
#define NRSLAM_VOLUME_DISPATCH(ctx, fn, ...) backends::cpu::fn(__VA_ARGS__)
#endif

// Bytes per voxel needed beyond the voxel data at most: warp centres + warped (24) and
// marching-cubes scratch (16).
constexpr std::size_t kExtraBytesPerVoxel = 40;

}  // namespace

// ---- options ----------------------------------------------------------------------------------

TsdfVolumeOptions::TsdfVolumeOptions() {
  channels.push_back({"temperature", static_cast<float>(DefaultPouringTemperatureC())});
}

TsdfVolumeOptions TsdfVolumeOptions::FromBounds(const Eigen::Vector3d& min, const Eigen::Vector3d& max,
                                                double voxel) {
  TsdfVolumeOptions o;
  o.voxel_size = voxel;
  o.origin = min;
  for (int k = 0; k < 3; ++k) {
    const double n = voxel > 0 ? std::ceil((max[k] - min[k]) / voxel) + 1 : 0;
    o.dims[k] = std::isfinite(n) && n < 1e9 ? std::max(2, static_cast<int>(n)) : 0;
  }
  return o;
}

Status TsdfVolumeOptions::Validate() const {
  constexpr const char* kOwner = "TsdfVolumeOptions";
  NRSLAM_OPTION_FINITE(kOwner, voxel_size);
  NRSLAM_OPTION_GT(kOwner, voxel_size, 0);
  for (int k = 0; k < 3; ++k) {
    if (!std::isfinite(origin[k]))
      return InvalidArgument(std::string(kOwner) + ".origin[" + std::to_string(k) + "] = " + std::to_string(origin[k]) +
                             ": must be finite");
    if (dims[k] < 2)
      return InvalidArgument(std::string(kOwner) + ".dims[" + std::to_string(k) + "] = " + std::to_string(dims[k]) +
                             ": must be >= 2");
  }
  NRSLAM_OPTION_FINITE(kOwner, truncation_voxels);
  NRSLAM_OPTION_GE(kOwner, truncation_voxels, 1);
  NRSLAM_OPTION_FINITE(kOwner, max_weight);
  NRSLAM_OPTION_GT(kOwner, max_weight, 0);
  NRSLAM_OPTION_FINITE(kOwner, channel_max_weight);
  NRSLAM_OPTION_GT(kOwner, channel_max_weight, 0);
  NRSLAM_OPTION_GT(kOwner, max_memory_bytes, 0);
  if (channels.size() > static_cast<std::size_t>(kMaxVolumeChannels))
    return InvalidArgument(std::string(kOwner) + ".channels has " + std::to_string(channels.size()) +
                           " entries: at most " + std::to_string(kMaxVolumeChannels));
  std::set<std::string> seen;
  for (std::size_t c = 0; c < channels.size(); ++c) {
    const auto& ch = channels[c];
    if (!ValidChannelName(ch.name))
      return InvalidArgument(std::string(kOwner) + ".channels[" + std::to_string(c) + "].name = '" + ch.name +
                             "': must be letters, digits or '_' and not a reserved PLY name");
    if (!seen.insert(ch.name).second)
      return InvalidArgument(std::string(kOwner) + ".channels[" + std::to_string(c) + "].name = '" + ch.name +
                             "': duplicate");
    if (ch.initial_value && !std::isfinite(*ch.initial_value))
      return InvalidArgument(std::string(kOwner) + ".channels[" + std::to_string(c) + "].initial_value: must be finite");
  }
  if (!thermal_channel.empty() && !seen.count(thermal_channel))
    return InvalidArgument(std::string(kOwner) + ".thermal_channel = '" + thermal_channel +
                           "': must name one of the channels (or be empty)");
  // Marching cubes numbers 3 edges per voxel with 32-bit ids, and CUB scans take an int count.
  const double nvox = static_cast<double>(dims[0]) * dims[1] * dims[2];
  if (3.0 * nvox + 1 >= 2147483647.0)
    return InvalidArgument(std::string(kOwner) + ".dims: " + std::to_string(static_cast<long long>(nvox)) +
                           " voxels: must be < 715 million");
  const double bytes = nvox * (20.0 + 4.0 * channels.size() + kExtraBytesPerVoxel);
  if (bytes > static_cast<double>(max_memory_bytes))
    return InvalidArgument(std::string(kOwner) + ": " + std::to_string(dims[0]) + " x " + std::to_string(dims[1]) +
                           " x " + std::to_string(dims[2]) + " voxels need up to " +
                           std::to_string(static_cast<long long>(bytes / (1 << 20))) +
                           " MiB (voxel data, warp and mesh scratch), more than max_memory_bytes = " +
                           std::to_string(max_memory_bytes >> 20) + " MiB");
  return Status::Ok();
}

Status MeshExtractionOptions::Validate() const {
  constexpr const char* kOwner = "MeshExtractionOptions";
  NRSLAM_OPTION_FINITE(kOwner, min_weight);
  NRSLAM_OPTION_GT(kOwner, min_weight, 0);
  return Status::Ok();
}

// ---- implementation ----------------------------------------------------------------------------

class TsdfVolume::Impl {
 public:
  Context ctx;
  TsdfVolumeOptions options;
  kernels::VolumeGrid grid;
  std::size_t n = 0;
  Buffer<float> tsdf, weight, channels;
  Buffer<Float3> color;
  // Warp buffers (allocated on first use of a warp).
  Buffer<Float3> centres, warped;
  // Frame staging (CUDA).
  Buffer<float> depth, thermal;
  Buffer<std::uint8_t> bgr;
  // Marching-cubes scratch, kept between extractions (fresh pages cost more than the pass itself).
  mutable Buffer<std::uint32_t> mc_edge_ids, mc_cell_offsets;
  mutable Buffer<std::uint8_t> mc_temp;

  kernels::VolumeData Data() {
    kernels::VolumeData v;
    v.tsdf = tsdf.data();
    v.weight = weight.data();
    v.color = color.data();
    v.channels = channels.data();
    v.num_channels = static_cast<int>(options.channels.size());
    v.num_voxels = n;
    return v;
  }
  kernels::McArgs Mc(float min_weight) const {
    kernels::McArgs a;
    a.grid = grid;
    a.tsdf = tsdf.data();
    a.weight = weight.data();
    a.color = color.data();
    a.channels = channels.data();
    a.num_channels = static_cast<int>(options.channels.size());
    a.num_voxels = n;
    a.min_weight = min_weight;
    return a;
  }
};

TsdfVolume::TsdfVolume() : impl_(std::make_unique<Impl>()) {}
TsdfVolume::TsdfVolume(TsdfVolume&&) noexcept = default;
TsdfVolume& TsdfVolume::operator=(TsdfVolume&&) noexcept = default;
TsdfVolume::~TsdfVolume() = default;

Expected<TsdfVolume> TsdfVolume::Create(const Context& ctx, const TsdfVolumeOptions& options) {
  if (!ctx.valid()) return InvalidArgument("TsdfVolume::Create: empty Context");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  TsdfVolume v;
  Impl& im = *v.impl_;
  im.ctx = ctx;
  im.options = options;
  im.n = options.num_voxels();
  im.grid.nx = options.dims[0];
  im.grid.ny = options.dims[1];
  im.grid.nz = options.dims[2];
  im.grid.ox = static_cast<float>(options.origin.x());
  im.grid.oy = static_cast<float>(options.origin.y());
  im.grid.oz = static_cast<float>(options.origin.z());
  im.grid.voxel = static_cast<float>(options.voxel_size);
  auto t = Buffer<float>::Create(ctx, im.n);
  if (!t.ok()) return t.status().Prepend("TsdfVolume::Create (tsdf)");
  im.tsdf = std::move(t).value();
  auto w = Buffer<float>::Create(ctx, im.n);
  if (!w.ok()) return w.status().Prepend("TsdfVolume::Create (weight)");
  im.weight = std::move(w).value();
  auto c = Buffer<Float3>::Create(ctx, im.n);
  if (!c.ok()) return c.status().Prepend("TsdfVolume::Create (color)");
  im.color = std::move(c).value();
  auto ch = Buffer<float>::Create(ctx, im.n * options.channels.size());
  if (!ch.ok()) return ch.status().Prepend("TsdfVolume::Create (channels)");
  im.channels = std::move(ch).value();
  NRSLAM_RETURN_IF_ERROR(v.Reset());
  return v;
}

Status TsdfVolume::Reset() {
  Impl& im = *impl_;
  NRSLAM_RETURN_IF_ERROR(NRSLAM_VOLUME_DISPATCH(im.ctx, FillVolume, im.ctx, im.Data(), true, -1, 0.0f, false));
  return im.ctx.Synchronize();
}

Expected<VolumeIntegrationStats> TsdfVolume::Integrate(const RgbdObservation& f, const SpaceWarp* warp) {
  Impl& im = *impl_;
  const std::string where = "TsdfVolume::Integrate";
  {
    Status s = f.intrinsics.Validate();
    if (!s.ok()) return s.Prepend(where + ": intrinsics");
  }
  const int W = f.intrinsics.width, H = f.intrinsics.height;
  if (f.depth.empty()) return InvalidArgument(where + ": depth image is empty");
  if (f.depth.type() != CV_32FC1) return InvalidArgument(where + ": depth must be CV_32FC1 metres, got type " + std::to_string(f.depth.type()));
  if (f.depth.cols != W || f.depth.rows != H)
    return InvalidArgument(where + ": depth is " + std::to_string(f.depth.cols) + "x" + std::to_string(f.depth.rows) +
                           ", intrinsics say " + std::to_string(W) + "x" + std::to_string(H));
  if (!f.color.empty()) {
    if (f.color.type() != CV_8UC3) return InvalidArgument(where + ": color must be CV_8UC3 (BGR), got type " + std::to_string(f.color.type()));
    if (f.color.size() != f.depth.size())
      return InvalidArgument(where + ": color is " + std::to_string(f.color.cols) + "x" + std::to_string(f.color.rows) +
                             ", depth is " + std::to_string(W) + "x" + std::to_string(H));
  }
  if (!f.thermal.empty()) {
    if (f.thermal.type() != CV_32FC1) return InvalidArgument(where + ": thermal must be CV_32FC1 deg C, got type " + std::to_string(f.thermal.type()));
    if (f.thermal.size() != f.depth.size())
      return InvalidArgument(where + ": thermal is " + std::to_string(f.thermal.cols) + "x" +
                             std::to_string(f.thermal.rows) + ", depth is " + std::to_string(W) + "x" + std::to_string(H));
  }
  const Eigen::Matrix4d T = f.T_world_camera.matrix();
  if (!T.allFinite()) return InvalidArgument(where + ": T_world_camera is not finite");

  kernels::IntegrateArgs a;
  a.grid = im.grid;
  a.vol = im.Data();
  const SE3 T_cw = f.T_world_camera.inverse();
  const Eigen::Matrix3d R = T_cw.rotation_matrix();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) a.R[3 * r + c] = static_cast<float>(R(r, c));
    a.t[r] = static_cast<float>(T_cw.translation()[r]);
  }
  a.fx = static_cast<float>(f.intrinsics.fx);
  a.fy = static_cast<float>(f.intrinsics.fy);
  a.cx = static_cast<float>(f.intrinsics.cx);
  a.cy = static_cast<float>(f.intrinsics.cy);
  a.width = W;
  a.height = H;
  a.trunc = static_cast<float>(im.options.truncation());
  a.max_weight = im.options.max_weight;
  a.channel_max_weight = std::min(im.options.channel_max_weight, im.options.max_weight);
  a.thermal_channel = im.options.thermal_channel.empty() ? -1 : channel_index(im.options.thermal_channel);
  for (std::size_t c = 0; c < im.options.channels.size(); ++c)
    a.initial[c] = im.options.channels[c].initial_value.value_or(0.0f);

  // Images into the backend's memory (dense rows).
  const cv::Mat depth = f.depth.isContinuous() ? f.depth : f.depth.clone();
  const cv::Mat color = f.color.empty() || f.color.isContinuous() ? f.color : f.color.clone();
  const cv::Mat thermal = f.thermal.empty() || f.thermal.isContinuous() ? f.thermal : f.thermal.clone();
  const std::size_t npix = static_cast<std::size_t>(W) * H;
  if (im.ctx.is_cuda()) {
    if (!im.depth.has_context()) {
      im.depth = Buffer<float>::Create(im.ctx, 0).value();
      im.thermal = Buffer<float>::Create(im.ctx, 0).value();
      im.bgr = Buffer<std::uint8_t>::Create(im.ctx, 0).value();
    }
    NRSLAM_RETURN_IF_ERROR(im.depth.Upload(std::span<const float>(depth.ptr<float>(), npix)));
    a.depth = im.depth.data();
    if (!color.empty()) {
      NRSLAM_RETURN_IF_ERROR(im.bgr.Upload(std::span<const std::uint8_t>(color.ptr<std::uint8_t>(), 3 * npix)));
      a.bgr = im.bgr.data();
    }
    if (!thermal.empty() && a.thermal_channel >= 0) {
      NRSLAM_RETURN_IF_ERROR(im.thermal.Upload(std::span<const float>(thermal.ptr<float>(), npix)));
      a.thermal = im.thermal.data();
    }
  } else {
    a.depth = depth.ptr<float>();
    a.bgr = color.empty() ? nullptr : color.ptr<std::uint8_t>();
    a.thermal = thermal.empty() || a.thermal_channel < 0 ? nullptr : thermal.ptr<float>();
  }

  if (warp != nullptr) {
    if (!im.centres.has_context()) {
      auto c = Buffer<Float3>::Create(im.ctx, im.n);
      if (!c.ok()) return c.status().Prepend(where + ": voxel centres for the warp");
      NRSLAM_RETURN_IF_ERROR(NRSLAM_VOLUME_DISPATCH(im.ctx, VoxelCentres, im.ctx, im.grid, c->data()));
      im.centres = std::move(c).value();
      auto wp = Buffer<Float3>::Create(im.ctx, im.n);
      if (!wp.ok()) return wp.status().Prepend(where + ": warped voxel centres");
      im.warped = std::move(wp).value();
    }
    Status s = warp->Apply(im.centres, im.warped);
    if (!s.ok()) return s.Prepend(where + ": warp");
    if (im.warped.size() != im.n)
      return InternalError(where + ": the warp returned " + std::to_string(im.warped.size()) + " points for " +
                           std::to_string(im.n) + " voxels");
    if (im.warped.memory() != im.tsdf.memory())
      return InvalidArgument(where + ": the warp's output is not in the volume's backend memory");
    a.warped = im.warped.data();
  }

  backends::IntegrateResult r;
  NRSLAM_RETURN_IF_ERROR(NRSLAM_VOLUME_DISPATCH(im.ctx, Integrate, im.ctx, a, &r));
  VolumeIntegrationStats st;
  st.voxels_updated = r.updated;
  st.voxels_new = r.fresh;
  st.backend = im.ctx.backend();
  return st;
}

Expected<TriangleMesh> TsdfVolume::ExtractMesh(const MeshExtractionOptions& options, const SpaceWarp* warp) const {
  const Impl& im = *impl_;
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  const std::string where = "TsdfVolume::ExtractMesh";
  const kernels::McArgs a = im.Mc(options.min_weight);
  if (!im.mc_edge_ids.has_context()) {
    auto e = Buffer<std::uint32_t>::Create(im.ctx, 3 * im.n + 1);
    if (!e.ok()) return e.status().Prepend(where);
    auto c = Buffer<std::uint32_t>::Create(im.ctx, im.n + 1);
    if (!c.ok()) return c.status().Prepend(where);
    im.mc_edge_ids = std::move(e).value();
    im.mc_cell_offsets = std::move(c).value();
  }
  backends::McScratch s;
  s.edge_ids = im.mc_edge_ids.data();
  s.cell_offsets = im.mc_cell_offsets.data();
#if NRSLAM_WITH_CUDA
  if (im.ctx.is_cuda()) {
    std::size_t bytes = 0;
    NRSLAM_RETURN_IF_ERROR(backends::cuda::McTempBytes(im.n, &bytes));
    if (!im.mc_temp.has_context()) {
      auto t = Buffer<std::uint8_t>::Create(im.ctx, std::max<std::size_t>(bytes, 1));
      if (!t.ok()) return t.status().Prepend(where);
      im.mc_temp = std::move(t).value();
    }
    s.temp = im.mc_temp.data();
    s.temp_bytes = bytes;
  }
#endif
  backends::McCounts counts;
  NRSLAM_RETURN_IF_ERROR(NRSLAM_VOLUME_DISPATCH(im.ctx, McCount, im.ctx, a, s, &counts));
  const std::size_t nv = counts.vertices, nt = counts.triangles;
  const std::size_t nch = im.options.channels.size();
  TriangleMesh mesh;
  if (nv == 0 || nt == 0) return mesh;
  auto pos = Buffer<Float3>::Create(im.ctx, nv);
  auto nor = Buffer<Float3>::Create(im.ctx, nv);
  auto col = Buffer<Float3>::Create(im.ctx, nv);
  auto chv = Buffer<float>::Create(im.ctx, std::max<std::size_t>(nv * nch, 1));
  auto tri = Buffer<std::int32_t>::Create(im.ctx, 3 * nt);
  for (const Status& st : {pos.status(), nor.status(), col.status(), chv.status(), tri.status()})
    if (!st.ok()) return Status(st).Prepend(where);
  backends::McOutputs o;
  o.positions = pos->data();
  o.normals = nor->data();
  o.colors = col->data();
  o.channels = nch > 0 ? chv->data() : nullptr;
  o.triangles = tri->data();
  NRSLAM_RETURN_IF_ERROR(NRSLAM_VOLUME_DISPATCH(im.ctx, McEmit, im.ctx, a, s, counts, o));

  if (warp != nullptr) {
    auto wp = Buffer<Float3>::Create(im.ctx, nv);
    auto wn = Buffer<Float3>::Create(im.ctx, nv);
    if (!wp.ok()) return wp.status().Prepend(where);
    if (!wn.ok()) return wn.status().Prepend(where);
    Status st = warp->Apply(*pos, *wp, &*nor, &*wn);
    if (!st.ok()) return st.Prepend(where + ": warp");
    if (wp->size() != nv || wn->size() != nv)
      return InternalError(where + ": the warp returned the wrong number of points or normals");
    pos = std::move(wp);
    nor = std::move(wn);
  }

  auto hp = pos->ToHost();
  auto hn = nor->ToHost();
  auto hc = col->ToHost();
  auto hch = chv->ToHost();
  auto ht = tri->ToHost();
  for (const Status& st : {hp.status(), hn.status(), hc.status(), hch.status(), ht.status()})
    if (!st.ok()) return Status(st).Prepend(where);

  // Compact: keep vertices some triangle uses.
  std::vector<std::int32_t> remap(nv, -1);
  if (options.compact) {
    for (std::int32_t id : *ht) remap[static_cast<std::size_t>(id)] = 0;
    std::int32_t next = 0;
    for (auto& r : remap)
      if (r == 0) r = next++;
  } else {
    for (std::size_t i = 0; i < nv; ++i) remap[i] = static_cast<std::int32_t>(i);
  }
  std::size_t kept = 0;
  for (auto r : remap) kept += r >= 0 ? 1 : 0;
  mesh.positions.resize(kept);
  mesh.normals.resize(kept);
  mesh.colors.resize(kept);
  std::vector<std::vector<float>*> chans;
  for (const auto& ch : im.options.channels) {
    auto& v = mesh.scalars[ch.name];
    v.resize(kept);
    chans.push_back(&v);
  }
  for (std::size_t i = 0; i < nv; ++i) {
    const std::int32_t j = remap[i];
    if (j < 0) continue;
    const Float3 p = (*hp)[i], q = (*hn)[i], c = (*hc)[i];
    mesh.positions[j] = {p.x, p.y, p.z};
    Eigen::Vector3f nn(q.x, q.y, q.z);
    const float len = nn.norm();
    mesh.normals[j] = len > 0 && std::isfinite(len) ? Eigen::Vector3f(nn / len) : Eigen::Vector3f(0, 0, 1);
    auto to8 = [](float v) { return static_cast<std::uint8_t>(std::clamp(std::lround(v), 0L, 255L)); };
    mesh.colors[j] = Rgb8{to8(c.x), to8(c.y), to8(c.z)};
    for (std::size_t k = 0; k < nch; ++k) (*chans[k])[j] = (*hch)[k * nv + i];
  }
  mesh.triangles.resize(nt);
  for (std::size_t t = 0; t < nt; ++t)
    for (int k = 0; k < 3; ++k) mesh.triangles[t][k] = remap[static_cast<std::size_t>((*ht)[3 * t + k])];
  return mesh;
}

int TsdfVolume::channel_index(const std::string& name) const {
  const auto& ch = impl_->options.channels;
  for (std::size_t c = 0; c < ch.size(); ++c)
    if (ch[c].name == name) return static_cast<int>(c);
  return -1;
}

Status TsdfVolume::FillChannel(const std::string& channel, float value, bool observed_only) {
  Impl& im = *impl_;
  const int c = channel_index(channel);
  if (c < 0) return NotFound("TsdfVolume::FillChannel: no channel '" + channel + "'");
  if (!std::isfinite(value)) return InvalidArgument("TsdfVolume::FillChannel: value is not finite");
  NRSLAM_RETURN_IF_ERROR(NRSLAM_VOLUME_DISPATCH(im.ctx, FillVolume, im.ctx, im.Data(), false, c, value, observed_only));
  return im.ctx.Synchronize();
}

Status TsdfVolume::SetChannelFromModel(
    const std::string& channel, const std::function<float(const Eigen::Vector3f&, float, float)>& model,
    bool observed_only) {
  Impl& im = *impl_;
  const int c = channel_index(channel);
  if (c < 0) return NotFound("TsdfVolume::SetChannelFromModel: no channel '" + channel + "'");
  if (!model) return InvalidArgument("TsdfVolume::SetChannelFromModel: empty model");
  auto w = im.weight.ToHost();
  if (!w.ok()) return w.status();
  std::vector<float> vals(im.n);
  float* dev = im.channels.data() + static_cast<std::size_t>(c) * im.n;
  NRSLAM_RETURN_IF_ERROR(detail::CopyFromBackend(im.ctx, vals.data(), dev, im.n * sizeof(float)));
  for (std::size_t i = 0; i < im.n; ++i) {
    if (observed_only && !((*w)[i] > 0)) continue;
    int x, y, z;
    kernels::VoxelCoords(im.grid, i, &x, &y, &z);
    const float v = model(VoxelCentre(x, y, z), vals[i], (*w)[i]);
    if (!std::isfinite(v))
      return InvalidArgument("TsdfVolume::SetChannelFromModel: the model gave a non-finite value at voxel (" +
                             std::to_string(x) + ", " + std::to_string(y) + ", " + std::to_string(z) +
                             "); nothing was changed");
    vals[i] = v;
  }
  return detail::CopyToBackend(im.ctx, dev, vals.data(), im.n * sizeof(float));
}

Expected<std::vector<float>> TsdfVolume::SampleChannel(const std::string& channel,
                                                       const std::vector<Eigen::Vector3f>& points,
                                                       float min_weight) const {
  const Impl& im = *impl_;
  const int c = channel_index(channel);
  if (c < 0) return NotFound("TsdfVolume::SampleChannel: no channel '" + channel + "'");
  auto w = im.weight.ToHost();
  if (!w.ok()) return w.status();
  std::vector<float> vals(im.n);
  NRSLAM_RETURN_IF_ERROR(detail::CopyFromBackend(im.ctx, vals.data(),
                                                 im.channels.data() + static_cast<std::size_t>(c) * im.n,
                                                 im.n * sizeof(float)));
  std::vector<float> out(points.size(), std::numeric_limits<float>::quiet_NaN());
  const int n[3] = {im.grid.nx, im.grid.ny, im.grid.nz};
  const float o[3] = {im.grid.ox, im.grid.oy, im.grid.oz};
  for (std::size_t k = 0; k < points.size(); ++k) {
    int i0[3];
    float u[3];
    bool inside = true;
    for (int ax = 0; ax < 3; ++ax) {
      const float g = (points[k][ax] - o[ax]) / im.grid.voxel;
      if (!(g >= 0.0f && g <= static_cast<float>(n[ax] - 1))) {
        inside = false;
        break;
      }
      i0[ax] = std::min(static_cast<int>(std::floor(g)), n[ax] - 2);
      u[ax] = g - static_cast<float>(i0[ax]);
    }
    if (!inside) continue;
    float corner[8];
    bool ok = true;
    for (int cc = 0; cc < 8 && ok; ++cc) {
      const std::size_t idx =
          kernels::VoxelIndex(im.grid, i0[0] + (cc & 1), i0[1] + ((cc >> 1) & 1), i0[2] + ((cc >> 2) & 1));
      ok = (*w)[idx] >= min_weight;
      corner[cc] = vals[idx];
    }
    if (ok) out[k] = kernels::KuhnInterpolate(corner, u[0], u[1], u[2]);
  }
  return out;
}

Expected<VolumeHostCopy> TsdfVolume::ToHost() const {
  const Impl& im = *impl_;
  VolumeHostCopy h;
  h.dims = im.options.dims;
  auto t = im.tsdf.ToHost();
  auto w = im.weight.ToHost();
  auto c = im.color.ToHost();
  auto ch = im.channels.ToHost();
  for (const Status& st : {t.status(), w.status(), c.status(), ch.status()})
    if (!st.ok()) return Status(st).Prepend("TsdfVolume::ToHost");
  h.tsdf = std::move(t).value();
  h.weight = std::move(w).value();
  h.color = std::move(c).value();
  for (std::size_t k = 0; k < im.options.channels.size(); ++k)
    h.channels.emplace_back(ch->begin() + static_cast<std::ptrdiff_t>(k * im.n),
                            ch->begin() + static_cast<std::ptrdiff_t>((k + 1) * im.n));
  return h;
}

const Context& TsdfVolume::context() const { return impl_->ctx; }
const TsdfVolumeOptions& TsdfVolume::options() const { return impl_->options; }
Eigen::Vector3f TsdfVolume::VoxelCentre(int x, int y, int z) const {
  const Float3 p = kernels::VoxelCentre(impl_->grid, x, y, z);
  return {p.x, p.y, p.z};
}
std::size_t TsdfVolume::memory_bytes() const {
  const Impl& im = *impl_;
  return im.tsdf.capacity() * 4 + im.weight.capacity() * 4 + im.color.capacity() * 12 + im.channels.capacity() * 4 +
         (im.centres.capacity() + im.warped.capacity()) * 12 + im.depth.capacity() * 4 + im.thermal.capacity() * 4 +
         im.bgr.capacity() + (im.mc_edge_ids.capacity() + im.mc_cell_offsets.capacity()) * 4 + im.mc_temp.capacity();
}
const Buffer<float>& TsdfVolume::tsdf() const { return impl_->tsdf; }
const Buffer<float>& TsdfVolume::weight() const { return impl_->weight; }
const Buffer<Float3>& TsdfVolume::color() const { return impl_->color; }
const Buffer<float>& TsdfVolume::channels() const { return impl_->channels; }

}  // namespace nrslam
