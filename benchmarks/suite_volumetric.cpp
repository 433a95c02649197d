// Suite "volumetric": the canonical TSDF volume. A 640 x 480 RGB-D + thermal frame of the synthetic
// casting scene integrated into a 1 mm volume over the mould (rigid, and through an identity warp
// that copies the voxel centres in the backend's memory, i.e. the cost of the warped path without
// a real field); marching cubes of the fused volume (with download and host mesh assembly).
#include <cmath>

#include "bench.hpp"

namespace nrslam::bench {
namespace {

class CopyWarp : public SpaceWarp {
 public:
  Status Apply(const Buffer<Float3>& points, Buffer<Float3>& out, const Buffer<Float3>*, Buffer<Float3>*) const override {
    NRSLAM_RETURN_IF_ERROR(out.Resize(points.size()));
    return detail::CopyWithinBackend(points.context(), out.data(), points.data(), points.size_bytes());
  }
};

void RunVolumetric(const SuiteEnv& env, Reporter& rep) {
  const Context host = Context::Cpu();
  sim::CastingSceneOptions so;  // 640 x 480
  const int last = 150;
  auto scene = Check(sim::CastingScene::Create(host, so, last), "casting scene");
  const int nframes = env.quick ? 3 : 8;
  std::vector<RgbdObservation> frames;
  for (int f = last - nframes + 1; f <= last; ++f) {
    auto fr = Check(scene.Render(f), "render");
    RgbdObservation o;
    o.depth = fr.depth;
    o.color = fr.color;
    o.thermal = fr.thermal;
    o.intrinsics = scene.intrinsics();
    o.T_world_camera = *fr.gt_T_world_camera;
    frames.push_back(o);
  }
  const PointCloud gt = scene.CanonicalSurface();
  Eigen::Vector3f lo = gt.positions[0], hi = gt.positions[0];
  for (const auto& p : gt.positions) {
    lo = lo.cwiseMin(p);
    hi = hi.cwiseMax(p);
  }
  const double voxel = 0.001;
  const auto opts = TsdfVolumeOptions::FromBounds(lo.cast<double>().array() - 0.005, hi.cast<double>().array() + 0.005, voxel);
  const int repeats = env.quick ? 3 : 9;
  const CopyWarp warp;
  for (const Context& ctx : env.contexts) {
    const std::string backend(ToString(ctx.backend()));
    const std::string dims = std::to_string(opts.dims[0]) + "x" + std::to_string(opts.dims[1]) + "x" + std::to_string(opts.dims[2]);
    for (bool warped : {false, true}) {
      auto vol = Check(TsdfVolume::Create(ctx, opts), "volume");
      std::size_t k = 0, updated = 0;
      auto samples = TimeRepeated(ctx, 1, repeats, [&] {
        auto st = Check(vol.Integrate(frames[k++ % frames.size()], warped ? &warp : nullptr), "integrate");
        updated = st.voxels_updated;
      });
      Record r;
      r.suite = "volumetric";
      r.case_name = std::string(warped ? "integrate_640x480_copywarp_" : "integrate_640x480_rigid_") + dims + "_1mm";
      r.backend = backend;
      r.device = ctx.device_name();
      r.items = static_cast<double>(opts.num_voxels());
      r.samples_ms = samples;
      r.Metric("voxels", static_cast<double>(opts.num_voxels()));
      r.Metric("voxels_updated_last", static_cast<double>(updated));
      r.Metric("volume_mib", static_cast<double>(vol.memory_bytes()) / (1 << 20));
      r.Metric("includes_frame_upload", ctx.is_cuda());
      rep.Add(std::move(r));
    }
    auto vol = Check(TsdfVolume::Create(ctx, opts), "volume");
    for (const auto& f : frames) Check(vol.Integrate(f), "integrate");
    std::size_t nv = 0, nt = 0;
    auto samples = TimeRepeated(ctx, 1, repeats, [&] {
      auto m = Check(vol.ExtractMesh(), "mesh");
      nv = m.num_vertices();
      nt = m.num_triangles();
    });
    Record r;
    r.suite = "volumetric";
    r.case_name = "marching_cubes_" + dims + "_1mm";
    r.backend = backend;
    r.device = ctx.device_name();
    r.items = static_cast<double>(opts.num_voxels());
    r.samples_ms = samples;
    r.Metric("vertices", static_cast<double>(nv));
    r.Metric("triangles", static_cast<double>(nt));
    r.Metric("frames_fused", static_cast<double>(frames.size()));
    r.Metric("includes_download_and_host_assembly", true);
    rep.Add(std::move(r));
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("volumetric", "TSDF volume: integrate a 640x480 casting frame (rigid, copy warp); marching cubes",
                   RunVolumetric);

}  // namespace nrslam::bench
