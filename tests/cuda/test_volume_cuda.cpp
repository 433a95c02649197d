// CPU vs CUDA equivalence of the TSDF volume: integration (with and without a warp) and marching
// cubes on the same synthetic frames. The element functions are the same code; float contraction
// (FMA) on the device can move values by rounding. Most voxels agree to rounding: D within 1e-4
// (of a normalised D in [-1, 1]), colours and temperature within 1e-2. A voxel whose projection
// lands on a pixel border, on the truncation band's edge or on the bilinear/nearest depth decision
// in some frame can take another observation there (measured on an H100: weights differ at 6-10 of
// 36k observed voxels, values beyond rounding at 1061-1220 = 3.4 %, at most |dD| 0.09, one grey
// level, 0.7 deg C: one pixel's worth of the test's colour and temperature gradients); such voxels
// must be < 5 % of the observed ones, and even they stay within dD 0.25, 8 grey levels and 5 deg C of
// the CPU. Meshes: vertex counts within 0.5 %, and identical meshes when no voxel differs.
#include <catch2/catch.hpp>

#include <algorithm>

#include "support/test_support.hpp"
#include "volumetric/volume_test_util.hpp"

using namespace nrslam;

namespace {

test::Scene Sphere() {
  test::Scene s = test::SphereScene(Eigen::Vector3d(0.001, -0.002, 0.0005), 0.02);
  s.r = [](const Eigen::Vector3d& p) { return 128 + 2000 * p.x(); };
  s.g = [](const Eigen::Vector3d& p) { return 128 + 2000 * p.y(); };
  s.b = [](const Eigen::Vector3d& p) { return 128 + 2000 * p.z(); };
  s.temperature = [](const Eigen::Vector3d& p) { return 1200 + 2000 * p.x() + 1000 * p.y() - 500 * p.z(); };
  return s;
}

void Fuse(TsdfVolume& v, const SpaceWarp* warp, const SE3& S) {
  const auto scene = Sphere();
  for (const SE3& pose : test::AroundViews(Eigen::Vector3d::Zero(), 0.12)) {
    auto f = test::Render(scene, test::SmallCamera(320, 240, 400), pose);
    f.T_world_camera = S * pose;
    auto st = v.Integrate(f, warp);
    INFO(st.status().ToString());
    REQUIRE(st.ok());
    CHECK(st->backend == v.context().backend());
  }
}

}  // namespace

TEST_CASE("volume cuda matches cpu: integration and marching cubes", "[cuda][volumetric]") {
  auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d::Constant(-0.03), Eigen::Vector3d::Constant(0.03), 0.001);
  o.channels.push_back({"age", 0.0f});
  for (bool warped : {false, true}) {
    const SE3 S = warped ? SE3(Eigen::Quaterniond(Eigen::AngleAxisd(0.2, Eigen::Vector3d::UnitY())), Eigen::Vector3d(0.002, 0, 0))
                         : SE3::Identity();
    const test::RigidTestWarp warp{S};
    auto vc = TsdfVolume::Create(test::CpuContext(), o).value();
    auto vg = TsdfVolume::Create(test::CudaContext(), o).value();
    Fuse(vc, warped ? &warp : nullptr, S);
    Fuse(vg, warped ? &warp : nullptr, S);
    auto hc = vc.ToHost().value(), hg = vg.ToHost().value();
    std::size_t observed = 0, wdiff = 0, vdiff = 0;
    double dmax = 0, cmax = 0, tmax = 0;
    for (std::size_t i = 0; i < hc.tsdf.size(); ++i) {
      observed += hc.weight[i] > 0 ? 1 : 0;
      if (hc.weight[i] != hg.weight[i]) {
        ++wdiff;
        continue;
      }
      const double dd = std::abs(hc.tsdf[i] - hg.tsdf[i]);
      const double dc = std::max({std::abs(hc.color[i].x - hg.color[i].x), std::abs(hc.color[i].y - hg.color[i].y),
                                  std::abs(hc.color[i].z - hg.color[i].z)});
      const double dt = std::abs(hc.channels[0][i] - hg.channels[0][i]);
      vdiff += dd >= 1e-4 || dc >= 1e-2 || dt >= 1e-2 ? 1 : 0;
      dmax = std::max(dmax, dd);
      cmax = std::max(cmax, dc);
      tmax = std::max(tmax, dt);
      REQUIRE(hc.channels[1][i] == hg.channels[1][i]);
    }
    INFO("warped " << warped << ": observed " << observed << ", weights differ at " << wdiff
                   << ", values beyond rounding at " << vdiff << ", max |dD| " << dmax << ", max |dRGB| " << cmax
                   << ", max |dT| " << tmax);
    CHECK(observed > 10000);
    CHECK(wdiff + vdiff <= observed / 20);
    CHECK(dmax < 0.25);
    CHECK(cmax < 8);
    CHECK(tmax < 5);

    auto mc = vc.ExtractMesh().value();
    auto mg = vg.ExtractMesh().value();
    INFO("cpu mesh " << mc.num_vertices() << " / " << mc.num_triangles() << ", cuda " << mg.num_vertices() << " / "
                     << mg.num_triangles());
    REQUIRE(mg.Validate().ok());
    const double dv = std::abs(static_cast<double>(mc.num_vertices()) - static_cast<double>(mg.num_vertices()));
    CHECK(dv <= 0.005 * mc.num_vertices());
    if (wdiff == 0 && vdiff == 0 && mc.num_vertices() == mg.num_vertices() && mc.num_triangles() == mg.num_triangles()) {
      // Same topology: same order (both emit in voxel order).
      double pmax = 0;
      for (std::size_t i = 0; i < mc.num_vertices(); ++i)
        pmax = std::max(pmax, static_cast<double>((mc.positions[i] - mg.positions[i]).norm()));
      CHECK(pmax < 1e-6);
      CHECK(mc.triangles == mg.triangles);
    }
  }
}

TEST_CASE("volume cuda: fill, reset, channel model and bad inputs", "[cuda][volumetric]") {
  auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d::Constant(-0.03), Eigen::Vector3d::Constant(0.03), 0.0015);
  auto v = TsdfVolume::Create(test::CudaContext(), o).value();
  CHECK(v.tsdf().memory() == MemoryKind::kCuda);
  Fuse(v, nullptr, SE3::Identity());
  REQUIRE(v.FillChannel("temperature", 30.0f).ok());
  REQUIRE(v.SetChannelFromModel("temperature", [](const Eigen::Vector3f&, float t, float) { return t + 1; }).ok());
  auto h = v.ToHost().value();
  for (std::size_t i = 0; i < h.weight.size(); ++i)
    if (h.weight[i] > 0) REQUIRE(h.channels[0][i] == 31.0f);
  RgbdObservation bad;
  bad.intrinsics = test::SmallCamera();
  CHECK(v.Integrate(bad).status().code() == StatusCode::kInvalidArgument);
  REQUIRE(v.Reset().ok());
  CHECK(v.ExtractMesh().value().empty());
}
