// CPU vs CUDA equivalence of VolumetricFusion: the same casting frames through the whole per-frame
// pipeline (ICP, dense association, anchors, GN/PCG solve, fusion through the warp) on both
// backends. The pieces' kernels round differently (FMA, atomics order), so the comparison is on
// outcomes: camera poses within 0.2 mm, node counts within 3 %, the deformed meshes within a small
// fraction of a voxel of each other, and both against the ground-truth surface.
#include <catch2/catch.hpp>

#include "support/test_support.hpp"

using namespace nrslam;

TEST_CASE("cuda fusion: the casting pipeline on CUDA matches the CPU oracle", "[cuda][volumetric]") {
  const Context cpu = test::CpuContext();
  const Context gpu = test::CudaContext();
  const test::CastingCase cc = test::RenderCasting(cpu, 320, 240, 262.5, 145, 150);
  const std::vector<io::Frame>& frames = cc.frames;
  const PointCloud& gt = cc.gt;
  REQUIRE(gt.size() > 1000);
  VolumetricFusionOptions o = VolumetricFusionOptions::Fast();  // GN/PCG on both backends
  o.max_samples = 20000;
  o.keyframes.matcher.cuda_type.reset();  // the same (host SIFT) anchors on both; native ORB: below
  auto a = VolumetricFusion::Create(cpu, cc.intrinsics, o, *frames[0].gt_T_world_camera).value();
  auto b = VolumetricFusion::Create(gpu, cc.intrinsics, o, *frames[0].gt_T_world_camera).value();
  for (const auto& f : frames) {
    const FusionFrame ff = test::ToFusionFrame(f);
    auto ra = a.Process(ff);
    auto rb = b.Process(ff);
    REQUIRE(ra.ok());
    REQUIRE(rb.ok());
    CHECK(ra->fused == rb->fused);
    CHECK(rb->integration.backend == BackendKind::kCuda);
    if (rb->solved) {
      CHECK(rb->solve.backend == BackendKind::kCuda);
      CHECK(rb->solve.method == "gauss_newton_pcg");
    }
    CHECK((ra->T_world_camera.inverse() * rb->T_world_camera).translation().norm() < 2e-4);
  }
  // Nodes are inserted where the fused surface is not covered; rounding moves that surface by a
  // little, so the counts may differ slightly (measured on an H100: 3236 CPU, 3203 CUDA).
  INFO("nodes: cpu " << a.field().num_nodes() << ", cuda " << b.field().num_nodes());
  CHECK(std::abs(a.field().num_nodes() - b.field().num_nodes()) <= 0.03 * a.field().num_nodes());
  auto ma = a.DeformedMesh().value();
  auto mb = b.DeformedMesh().value();
  REQUIRE(ma.num_triangles() > 1000);
  CHECK(std::abs(static_cast<double>(ma.num_vertices()) - static_cast<double>(mb.num_vertices())) <
        0.01 * static_cast<double>(ma.num_vertices()));
  auto ab = CompareSurfaces(mb, ma.Vertices()).value();
  INFO("CUDA vs CPU mesh: accuracy RMS " << ab.accuracy.rms_mm << " mm, completeness RMS " << ab.completeness.rms_mm);
  CHECK(ab.accuracy.rms_mm < 0.1 * o.voxel_size * 1e3);
  SurfaceComparisonOptions co;
  co.max_distance = 0.003;
  auto ga = CompareSurfaces(ma, gt, co).value();
  auto gb = CompareSurfaces(mb, gt, co).value();
  CHECK(gb.accuracy.rms_mm < 0.5 * o.voxel_size * 1e3);
  CHECK(std::abs(gb.accuracy.rms_mm - ga.accuracy.rms_mm) < 0.05);
  CHECK(gb.temperature_error_pct < 1.0);
}

// The CUDA defaults (anchors from native ORB on the device) on the case and bounds of the CPU run
// of both anchor front ends in tests/volumetric/test_volumetric_fusion.cpp.
TEST_CASE("cuda fusion: native ORB anchors on the device, casting scene against GT", "[cuda][volumetric]") {
  const Context cpu = test::CpuContext();
  const Context gpu = test::CudaContext();
  const int last = 150, first = 146;
  const test::CastingCase cc = test::RenderCasting(cpu, 160, 120, 131.25, first, last);
  const std::vector<io::Frame>& frames = cc.frames;
  const PointCloud& gt = cc.gt;
  REQUIRE(gt.size() > 1000);
  VolumetricFusionOptions o = VolumetricFusionOptions::Fast();
  o.auto_bounds = false;
  o.bounds_min = cc.lo.cast<double>().array() - 0.006;
  o.bounds_max = cc.hi.cast<double>().array() + 0.006;
  o.max_samples = 6000;
  auto fusion = VolumetricFusion::Create(gpu, cc.intrinsics, o, *frames[0].gt_T_world_camera).value();
  int fused = 0, anchors = 0;
  bool anchors_on_device = false;
  for (std::size_t k = 0; k < frames.size(); ++k) {
    auto r = fusion.Process(test::ToFusionFrame(frames[k]));
    REQUIRE(r.ok());
    fused += r->fused;
    anchors += static_cast<int>(r->anchors);
    for (const auto& t : r->timings)
      anchors_on_device = anchors_on_device || (t.stage == "anchors" && t.backend == BackendKind::kCuda);
    const SE3 e = frames[k].gt_T_world_camera->inverse() * r->T_world_camera;
    CHECK(e.translation().norm() < 1e-3);
  }
  CHECK(fused == last - first + 1);
  CHECK(anchors > 0);
  CHECK(anchors_on_device);
  auto mesh = fusion.DeformedMesh().value();
  REQUIRE(mesh.num_triangles() > 500);
  SurfaceComparisonOptions co;
  co.max_distance = 0.003;
  auto cmp = CompareSurfaces(mesh, gt, co).value();
  INFO("accuracy RMS " << cmp.accuracy.rms_mm << " mm; temperature " << cmp.temperature_error_pct << " %");
  CHECK(cmp.accuracy.rms_mm * 1e-3 < 0.5 * o.voxel_size);
  CHECK(cmp.accuracy.beyond < mesh.num_vertices() / 20);
  CHECK(cmp.temperature_error_pct < 1.5);
}
