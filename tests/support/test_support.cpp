#include "support/test_support.hpp"

#include <catch2/catch.hpp>
#include <cmath>
#include <cstdlib>
#include <filesystem>

namespace nrslam::test {

std::optional<std::string> DataDir() {
  std::string dir = NRSLAM_DEFAULT_DATA_DIR;
  if (const char* env = std::getenv("NRSLAM_DATA_DIR"); env && *env) dir = env;
  if (!std::filesystem::is_directory(dir)) return std::nullopt;
  return dir;
}

std::optional<std::string> DataPath(const std::string& relative, const std::string& skipping) {
  auto d = DataDir();
  if (!d) {
    WARN("SKIPPED " << skipping << ": NRSLAM_DATA_DIR (default " << NRSLAM_DEFAULT_DATA_DIR << ") is absent");
    return std::nullopt;
  }
  const std::string p = *d + "/" + relative;
  if (!std::filesystem::exists(p)) {
    WARN("SKIPPED " << skipping << ": " << p << " is absent");
    return std::nullopt;
  }
  return p;
}

Context CpuContext() { return Context::Cpu(2); }

Context CudaContext() {
  ContextOptions o;
  o.backend = BackendKind::kCuda;
  return Context::Create(o).value();
}

std::vector<Eigen::Vector3f> SheetPoints(std::size_t n, float wx, float wy, std::uint64_t seed,
                                         std::vector<Eigen::Vector3f>* normals) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<float> ux(0.f, wx), uy(0.f, wy);
  const float a = 0.004f, l = 0.012f, z0 = 0.08f;
  std::vector<Eigen::Vector3f> pts(n);
  if (normals) normals->resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    const float x = ux(rng), y = uy(rng);
    const float z = z0 + a * std::sin(x / l) * std::cos(y / l);
    pts[i] = {x, y, z};
    if (normals) {
      const float dzdx = a / l * std::cos(x / l) * std::cos(y / l);
      const float dzdy = -a / l * std::sin(x / l) * std::sin(y / l);
      (*normals)[i] = Eigen::Vector3f(-dzdx, -dzdy, 1.f).normalized();
    }
  }
  return pts;
}

CastingCase RenderCasting(const Context& ctx, int width, int height, double focal_px, int first, int last) {
  sim::CastingSceneOptions so;
  so.width = width;
  so.height = height;
  so.focal_px = focal_px;
  auto scene = sim::CastingScene::Create(ctx, so, last).value();
  CastingCase c;
  c.intrinsics = scene.intrinsics();
  for (int k = first; k <= last; ++k) c.frames.push_back(scene.Render(k).value());
  c.gt = scene.CanonicalSurface();  // the cells the rendered frames saw
  if (!c.gt.positions.empty()) {
    c.lo = c.hi = c.gt.positions[0];
    for (const auto& p : c.gt.positions) {
      c.lo = c.lo.cwiseMin(p);
      c.hi = c.hi.cwiseMax(p);
    }
  }
  return c;
}

FusionFrame ToFusionFrame(const io::Frame& f) {
  FusionFrame o;
  o.depth = f.depth;
  o.color = f.color;
  o.thermal = f.thermal;
  o.timestamp = f.timestamp;
  return o;
}

sim::TissueSceneOptions RelocalisationScan() {
  sim::TissueSceneOptions o;
  o.width = 320;
  o.height = 240;
  o.focal_px = 400;
  o.camera_distance_m = 0.04;
  o.noise_sigma = 1.0;
  o.breathing = false;
  o.trajectory = sim::Trajectory::kScan;
  o.camera_speed_m_per_frame = 0.0012;
  return o;
}

StereoSlamOptions RelocalisationOptions(int keyframes) {
  StereoSlamOptions o = StereoSlamOptions::Default();
  o.templ.stride = 6;
  o.templ.cell_px = 6;
  o.mosaic_enabled = false;
  o.tracking.relocalisation_keyframes = keyframes;
  return o;
}

}  // namespace nrslam::test
