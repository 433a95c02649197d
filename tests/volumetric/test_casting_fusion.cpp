// Rigid-fusion sanity check on the synthetic casting scene: ground-truth poses, identity warp,
// the last frames of a pour integrated with depth, colour and thermal; the marching-cubes mesh
// against the ground-truth canonical (last-frame) surface and its temperature.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <unordered_map>

#include "support/test_support.hpp"

using namespace nrslam;

namespace {

// Nearest neighbour over a point set through a uniform hash grid.
class PointGrid {
 public:
  PointGrid(const std::vector<Eigen::Vector3f>& pts, float cell) : pts_(pts), cell_(cell) {
    for (std::size_t i = 0; i < pts.size(); ++i) map_[Key(Cell(pts[i]))].push_back(static_cast<int>(i));
  }
  // Index of the nearest point within `radius` (<= cell), or -1.
  int Nearest(const Eigen::Vector3f& q, float* dist) const {
    const Eigen::Vector3i c = Cell(q);
    int best = -1;
    float bd = cell_ * cell_;
    for (int dz = -1; dz <= 1; ++dz)
      for (int dy = -1; dy <= 1; ++dy)
        for (int dx = -1; dx <= 1; ++dx) {
          auto it = map_.find(Key(c + Eigen::Vector3i(dx, dy, dz)));
          if (it == map_.end()) continue;
          for (int i : it->second) {
            const float d = (pts_[i] - q).squaredNorm();
            if (d < bd) {
              bd = d;
              best = i;
            }
          }
        }
    *dist = std::sqrt(bd);
    return best;
  }

 private:
  Eigen::Vector3i Cell(const Eigen::Vector3f& p) const { return (p / cell_).array().floor().cast<int>(); }
  static long long Key(const Eigen::Vector3i& c) {
    return (static_cast<long long>(c.x()) * 73856093LL) ^ (static_cast<long long>(c.y()) * 19349663LL) ^
           (static_cast<long long>(c.z()) * 83492791LL);
  }
  const std::vector<Eigen::Vector3f>& pts_;
  float cell_;
  std::unordered_map<long long, std::vector<int>> map_;
};

}  // namespace

TEST_CASE("volume: rigid fusion of the casting scene with GT poses matches the GT surface and temperature",
          "[volumetric][cpu][integration]") {
  const Context ctx = test::CpuContext();
  sim::CastingSceneOptions so;
  so.width = 320;
  so.height = 240;
  so.focal_px = 262.5;
  const int last = 150;  // 5 s into a 10 s pour
  auto scene = sim::CastingScene::Create(ctx, so, last).value();
  std::vector<RgbdObservation> frames;
  for (int f = last - 4; f <= last; ++f) {
    auto frame = scene.Render(f).value();
    RgbdObservation obs;
    obs.depth = frame.depth;
    obs.color = frame.color;
    obs.thermal = frame.thermal;
    obs.intrinsics = scene.intrinsics();
    obs.T_world_camera = *frame.gt_T_world_camera;
    frames.push_back(obs);
  }
  // The GT surface covers what the rendered frames saw.
  const PointCloud gt = scene.CanonicalSurface();
  REQUIRE(gt.size() > 1000);
  Eigen::Vector3f lo = gt.positions[0], hi = gt.positions[0];
  for (const auto& p : gt.positions) {
    lo = lo.cwiseMin(p);
    hi = hi.cwiseMax(p);
  }
  const double voxel = 0.0015;  // the seed's coarser resolution
  auto o = TsdfVolumeOptions::FromBounds(lo.cast<double>().array() - 0.006, hi.cast<double>().array() + 0.006, voxel);
  auto vol = TsdfVolume::Create(ctx, o).value();
  for (const auto& obs : frames) REQUIRE(vol.Integrate(obs).ok());
  auto mesh = vol.ExtractMesh().value();
  REQUIRE(mesh.num_triangles() > 2000);
  const PointGrid grid(gt.positions, 0.003f);
  const auto& gt_t = gt.scalars.at("temperature");
  const auto& mt = mesh.scalars.at("temperature");
  double s2 = 0, t_abs = 0;
  std::vector<double> terr, derr;
  std::size_t matched = 0;
  for (std::size_t i = 0; i < mesh.num_vertices(); ++i) {
    float d = 0;
    const int j = grid.Nearest(mesh.positions[i], &d);
    if (j < 0) continue;
    ++matched;
    s2 += static_cast<double>(d) * d;
    derr.push_back(d);
    const double et = std::abs(mt[i] - gt_t[j]);
    t_abs += et;
    terr.push_back(et);
  }
  REQUIRE(matched > mesh.num_vertices() * 9 / 10);
  std::sort(terr.begin(), terr.end());
  std::sort(derr.begin(), derr.end());
  const double rms = std::sqrt(s2 / matched);
  const double med_t = terr[terr.size() / 2];
  const double p90_t = terr[terr.size() * 9 / 10];
  INFO("vertices " << mesh.num_vertices() << ", triangles " << mesh.num_triangles() << " (" << matched << " within 3 mm of the GT surface); surface RMS "
                   << rms * 1e3 << " mm = " << rms / voxel << " voxels, 90th percentile " << derr[derr.size() * 9 / 10] * 1e3
                   << " mm; temperature |error| mean " << t_abs / matched << " C, median " << med_t << " C, 90th pct "
                   << p90_t << " C");
  // Measured (2 threads): RMS 0.21 mm = 0.14 voxel; temperature median 0.7 C, 90th percentile 2 C
  // (thermal noise 2 C; the largest errors sit at the melt / mould boundary, a 700 -> 25 C step).
  CHECK(rms < 0.25 * voxel);
  CHECK(med_t < 2.0);
  CHECK(p90_t < 8.0);
  // Printed for docs/volumetric.md (visible with -s).
  SUCCEED("casting rigid fusion measured");
}
