// VolumetricFusion: the non-rigid RGB-D pipeline against synthetic ground truth (casting scene),
// the rigid case against rigid fusion, and typed errors for bad frames.
#include <catch2/catch.hpp>

#include <cmath>
#include <limits>
#include <map>
#include <opencv2/imgcodecs.hpp>

#include "support/test_support.hpp"
#include "volumetric/volume_test_util.hpp"

using namespace nrslam;
using Catch::Detail::Approx;

namespace {

using test::ToFusionFrame;

FusionFrame ToFusionFrame(const RgbdObservation& f) {
  FusionFrame o;
  o.depth = f.depth;
  o.color = f.color;
  o.thermal = f.thermal;
  return o;
}

// A sphere with a colour texture (for the keyframe anchors).
test::Scene TexturedSphere(const Eigen::Vector3d& c, double r) {
  test::Scene s = test::SphereScene(c, r);
  auto tex = [c](const Eigen::Vector3d& p, double ph) {
    const Eigen::Vector3d d = (p - c).normalized();
    return 128 + 90 * std::sin(14 * d.x() + ph) * std::cos(11 * d.y() - ph) + 30 * std::sin(23 * d.z());
  };
  s.r = [tex](const Eigen::Vector3d& p) { return tex(p, 0.0); };
  s.g = [tex](const Eigen::Vector3d& p) { return tex(p, 1.0); };
  s.b = [tex](const Eigen::Vector3d& p) { return tex(p, 2.0); };
  return s;
}

}  // namespace

// The anchors with SIFT (the CPU default) and with native ORB (what a CUDA context runs by
// default; the CUDA run of this case is in tests/cuda/test_volumetric_fusion_cuda.cpp).
TEST_CASE("fusion: casting scene, non-rigid fusion matches the GT surface and temperature",
          "[volumetric][fusion]") {
  for (const FeatureType anchor_features : {FeatureType::kSift, FeatureType::kNativeOrb}) {
    INFO("anchor features " << ToString(anchor_features));
    const Context ctx = test::CpuContext();
    const int last = 150, first = 146;
    const test::CastingCase cc = test::RenderCasting(ctx, 160, 120, 131.25, first, last);
    const std::vector<io::Frame>& frames = cc.frames;
    const PointCloud& gt = cc.gt;
    REQUIRE(gt.size() > 1000);
    VolumetricFusionOptions o = VolumetricFusionOptions::Fast();
    o.auto_bounds = false;
    o.bounds_min = cc.lo.cast<double>().array() - 0.006;
    o.bounds_max = cc.hi.cast<double>().array() + 0.006;
    o.max_samples = 6000;
    o.keyframes.matcher.type = anchor_features;
    auto fusion = VolumetricFusion::Create(ctx, cc.intrinsics, o, *frames[0].gt_T_world_camera).value();
    int fused = 0, anchors = 0;
    for (std::size_t k = 0; k < frames.size(); ++k) {
      const auto& fr = frames[k];
      auto r = fusion.Process(ToFusionFrame(fr));
      REQUIRE(r.ok());
      fused += r->fused;
      anchors += static_cast<int>(r->anchors);
      if (k > 0) {
        CHECK(r->icp_ran);
        CHECK(r->solved);
        CHECK(r->optimisation_steps >= o.min_optimisation_steps);
        CHECK(r->solve.final_cost <= r->solve.initial_cost);
      }
      // Camera tracking: the estimated pose follows the GT pose.
      const SE3 e = fr.gt_T_world_camera->inverse() * r->T_world_camera;
      CHECK(e.translation().norm() < 1e-3);
    }
    CHECK(fused == last - first + 1);
    CHECK(fusion.field().num_nodes() > 50);
    auto mesh = fusion.DeformedMesh().value();
    REQUIRE(mesh.num_triangles() > 500);
    REQUIRE(mesh.scalars.count("temperature") == 1);
    SurfaceComparisonOptions co;
    co.max_distance = 0.003;
    auto cmp = CompareSurfaces(mesh, gt, co).value();
    const double voxel = o.voxel_size;
    INFO("accuracy RMS " << cmp.accuracy.rms_mm << " mm = " << cmp.accuracy.rms_mm * 1e-3 / voxel << " voxel ("
                         << cmp.accuracy.points << " vertices, " << cmp.accuracy.beyond << " beyond 3 mm); completeness RMS "
                         << cmp.completeness.rms_mm << " mm, fraction within 2 mm " << cmp.completeness_fraction
                         << "; temperature mean |error| " << cmp.temperature_mean_abs_c << " C = "
                         << cmp.temperature_error_pct << " % of " << cmp.temperature_range_c << " C");
    CHECK(cmp.accuracy.rms_mm * 1e-3 < 0.5 * voxel);
    CHECK(cmp.accuracy.beyond < mesh.num_vertices() / 20);
    CHECK(cmp.has_temperature);
    CHECK(cmp.temperature_error_pct < 1.5);
    CHECK(anchors > 0);
  }
}

TEST_CASE("fusion: on a rigid scene the non-rigid result equals rigid fusion", "[volumetric][fusion]") {
  const Context ctx = test::CpuContext();
  const CameraIntrinsics K = test::SmallCamera(160, 120, 200);
  const Eigen::Vector3d c(0, 0, 0.15);
  const double radius = 0.03;
  // A textured sphere in front of a small sphere and a wall: rigid, and with no rotational symmetry
  // (a lone sphere would leave the camera's rotation about it unobservable).
  const test::Scene big = TexturedSphere(c, radius);
  const test::Scene small = TexturedSphere(c + Eigen::Vector3d(0.035, 0.025, 0.01), 0.015);
  const test::Scene wall = test::PlaneScene(Eigen::Vector3d(0.2, 0.1, 1).normalized(), 0.2);
  test::Scene scene = big;
  scene.hit = [&](const Eigen::Vector3d& o, const Eigen::Vector3d& d) {
    double t = std::numeric_limits<double>::quiet_NaN();
    for (const test::Scene* s : {&big, &small, &wall}) {
      const double h = s->hit(o, d);
      if (std::isfinite(h) && !(h >= t)) t = h;
    }
    return t;
  };
  std::vector<RgbdObservation> frames;
  for (int k = 0; k < 6; ++k) {
    const double a = 0.03 * k;  // the camera circles the sphere slowly (1.7 deg per frame)
    const Eigen::Vector3d eye = c + 0.15 * Eigen::Vector3d(std::sin(a), 0.2 * std::sin(2 * a), -std::cos(a));
    frames.push_back(test::Render(scene, K, test::LookAt(eye, c)));
  }
  VolumetricFusionOptions o = VolumetricFusionOptions::Fast();
  o.voxel_size = 0.002;
  o.auto_bounds = false;
  o.bounds_min = c - Eigen::Vector3d(0.05, 0.05, 0.05);
  o.bounds_max = c + Eigen::Vector3d(0.06, 0.05, 0.08);
  o.max_samples = 5000;
  o.temperature = false;
  auto nonrigid = VolumetricFusion::Create(ctx, K, o, frames[0].T_world_camera).value();
  auto rigid = VolumetricFusion::Create(ctx, K, VolumetricFusionOptions::Rigid(o), frames[0].T_world_camera).value();
  for (std::size_t fi = 0; fi < frames.size(); ++fi) {
    const auto& f = frames[fi];
    auto a = nonrigid.Process(ToFusionFrame(f));
    auto b = rigid.Process(ToFusionFrame(f));
    REQUIRE(a.ok());
    REQUIRE(b.ok());
    INFO("frame " << a->index << ": " << a->reason << " | " << b->reason << "; samples " << a->samples << ", ICP inliers "
                   << a->icp.inliers << " rms " << a->icp.rms);
    CHECK(a->fused);
    CHECK(b->fused);
    CHECK(b->nodes == 0);
    CHECK((f.T_world_camera.inverse() * a->T_world_camera).translation().norm() < 5e-4);
    CHECK((f.T_world_camera.inverse() * b->T_world_camera).translation().norm() < 5e-4);
  }
  auto ma = nonrigid.CanonicalMesh().value();
  auto mb = rigid.CanonicalMesh().value();
  REQUIRE(ma.num_triangles() > 200);
  REQUIRE(mb.num_triangles() > 200);
  CHECK(ma.scalars.count("temperature") == 0);
  auto cmp = CompareSurfaces(ma, mb.Vertices()).value();
  double radial = 0;
  std::size_t on_big = 0;
  for (const auto& p : ma.positions) {
    const double e = std::abs((p.cast<double>() - c).norm() - radius);
    if (e < 0.004) {
      radial += e;
      ++on_big;
    }
  }
  REQUIRE(on_big > 100);
  radial /= static_cast<double>(on_big);
  INFO("non-rigid vs rigid mesh: accuracy RMS " << cmp.accuracy.rms_mm << " mm, completeness RMS "
                                                << cmp.completeness.rms_mm << " mm, within 2 mm "
                                                << cmp.completeness_fraction << "; mean |r - R| " << radial * 1e3 << " mm");
  // Measured: accuracy RMS 0.28 mm = 0.14 voxel, completeness RMS 0.22 mm, 99.5 % within 2 mm;
  // |r - R| 0.22 mm (2 threads).
  CHECK(cmp.accuracy.rms_mm < 0.2 * o.voxel_size * 1e3);
  CHECK(cmp.completeness.rms_mm < 0.2 * o.voxel_size * 1e3);
  CHECK(cmp.completeness_fraction > 0.99);
  CHECK(radial < 0.25 * o.voxel_size);
}

TEST_CASE("fusion: bad options and bad frames are typed errors and change nothing", "[volumetric][fusion]") {
  const Context ctx = test::CpuContext();
  const CameraIntrinsics K = test::SmallCamera(80, 60, 100);
  {
    VolumetricFusionOptions o;
    o.voxel_size = -1;
    auto e = VolumetricFusion::Create(ctx, K, o);
    CHECK(e.status().code() == StatusCode::kInvalidArgument);
    CHECK(e.status().message().find("voxel_size") != std::string::npos);
    o = VolumetricFusionOptions::Default();
    o.solver.pcg_iterations = 0;
    e = VolumetricFusion::Create(ctx, K, o);
    CHECK(e.status().message().find("solver") != std::string::npos);
    o = VolumetricFusionOptions::Default();
    o.channel_max_weight = -2;
    e = VolumetricFusion::Create(ctx, K, o);
    CHECK(e.status().code() == StatusCode::kInvalidArgument);
    CHECK(e.status().message().find("channel_max_weight") != std::string::npos);
    o = VolumetricFusionOptions::Default();
    o.auto_bounds = false;
    o.bounds_max = o.bounds_min;
    CHECK(!VolumetricFusion::Create(ctx, K, o).ok());
    CHECK(!VolumetricFusion::Create(ctx, CameraIntrinsics{}, VolumetricFusionOptions::Default()).ok());
    CHECK(!VolumetricFusion::Create(Context(), K).ok());
  }
  VolumetricFusionOptions o = VolumetricFusionOptions::Fast();
  o.voxel_size = 0.004;
  auto fusion = VolumetricFusion::Create(ctx, K, o).value();
  auto good = test::Render(TexturedSphere({0, 0, 0.2}, 0.05), K, SE3());
  auto expect = [&](FusionFrame f, FusionInputError want) {
    CHECK(fusion.CheckFrame(f) == want);
    auto r = fusion.Process(f);
    REQUIRE(!r.ok());
    CHECK(r.status().code() == StatusCode::kInvalidArgument);
    CHECK(r.status().message().rfind(std::string(ToString(want)), 0) == 0);
    CHECK(fusion.frames_processed() == 0);
    CHECK(!fusion.initialised());
  };
  FusionFrame f = ToFusionFrame(good);
  f.depth = cv::Mat();
  expect(f, FusionInputError::kEmptyDepth);
  f = ToFusionFrame(good);
  good.depth.convertTo(f.depth, CV_64F);
  expect(f, FusionInputError::kDepthType);
  f = ToFusionFrame(good);
  f.depth = cv::Mat(K.height + 1, K.width, CV_32FC1, cv::Scalar(0.2));
  expect(f, FusionInputError::kSizeMismatch);
  f = ToFusionFrame(good);
  f.color = cv::Mat(K.height, K.width, CV_8UC1, cv::Scalar(0));
  expect(f, FusionInputError::kColorType);
  f = ToFusionFrame(good);
  f.thermal = cv::Mat(K.height, K.width, CV_8UC1, cv::Scalar(0));
  expect(f, FusionInputError::kThermalType);
  f = ToFusionFrame(good);
  f.color = cv::Mat(K.height / 2, K.width / 2, CV_8UC3, cv::Scalar(0));
  expect(f, FusionInputError::kSizeMismatch);
  f = ToFusionFrame(good);
  f.depth = cv::Mat(K.height, K.width, CV_32FC1, cv::Scalar(std::nanf("")));
  expect(f, FusionInputError::kNoValidDepth);
  f.depth = cv::Mat(K.height, K.width, CV_32FC1, cv::Scalar(50.0));  // beyond max_depth
  expect(f, FusionInputError::kNoValidDepth);
  f = ToFusionFrame(good);
  CameraIntrinsics other = K;
  other.fx *= 1.1;
  f.intrinsics = other;
  expect(f, FusionInputError::kIntrinsicsMismatch);
  f = ToFusionFrame(good);
  f.timestamp = std::nan("");
  expect(f, FusionInputError::kBadTimestamp);
  // A good frame still works afterwards, and then a bad one leaves the model as it was.
  f = ToFusionFrame(good);
  f.intrinsics = K;
  auto r = fusion.Process(f);
  REQUIRE(r.ok());
  CHECK(r->fused);
  CHECK(fusion.frames_processed() == 1);
  const std::size_t nv = fusion.CanonicalMesh().value().num_vertices();
  CHECK(nv > 0);
  f.depth = cv::Mat(K.height, K.width, CV_32FC1, cv::Scalar(0.f));
  CHECK(!fusion.Process(f).ok());
  CHECK(fusion.frames_processed() == 1);
  CHECK(fusion.CanonicalMesh().value().num_vertices() == nv);
  // CompareSurfaces input checks.
  CHECK(!CompareSurfaces(TriangleMesh{}, PointCloud{}).ok());
  SurfaceComparisonOptions co;
  co.max_distance = 0;
  CHECK(!co.Validate().ok());
}

namespace {

// Connected components of a mesh (by shared vertices); returns the share of the largest.
double LargestComponentShare(const TriangleMesh& m, int* components) {
  std::vector<int> parent(m.num_vertices());
  for (std::size_t i = 0; i < parent.size(); ++i) parent[i] = static_cast<int>(i);
  auto find = [&](int x) {
    while (parent[x] != x) x = parent[x] = parent[parent[x]];
    return x;
  };
  for (const auto& t : m.triangles) {
    parent[find(t[1])] = find(t[0]);
    parent[find(t[2])] = find(t[0]);
  }
  std::map<int, int> size;
  for (std::size_t i = 0; i < parent.size(); ++i) ++size[find(static_cast<int>(i))];
  int best = 0;
  for (const auto& [r, n] : size) best = std::max(best, n);
  *components = static_cast<int>(size.size());
  return parent.empty() ? 0.0 : static_cast<double>(best) / static_cast<double>(parent.size());
}

}  // namespace

TEST_CASE("fusion: the two KillingFusion Snoopy frames fuse without tearing", "[volumetric][fusion][data]") {
  const auto dir = test::DataPath("killingfusion_snoopy_2frames", "two-frame non-rigid fusion of Snoopy");
  if (!dir) return;
  const Context ctx = test::CpuContext();
  CameraIntrinsics K;  // snoopy_calib.txt
  K.width = 640;
  K.height = 480;
  K.fx = K.fy = 517;
  K.cx = 320;
  K.cy = 240;
  std::vector<FusionFrame> frames;
  for (const char* id : {"000050", "000051"}) {
    const cv::Mat d = cv::imread(*dir + "/snoopy_depth_" + id + ".png", cv::IMREAD_UNCHANGED);
    const cv::Mat m = cv::imread(*dir + "/snoopy_omask_" + id + ".png", cv::IMREAD_UNCHANGED);
    REQUIRE(d.type() == CV_16UC1);
    REQUIRE(m.type() == CV_8UC1);
    FusionFrame f;
    d.convertTo(f.depth, CV_32F, 1e-3);  // millimetres
    f.depth.setTo(0, m == 0);             // the object only
    frames.push_back(f);
  }
  VolumetricFusionOptions o = VolumetricFusionOptions::ForVoxelSize(0.003);
  o.solver.method = NonRigidMethod::kGaussNewtonPcg;
  o.max_samples = 20000;
  o.max_depth = 1.5;
  o.temperature = false;
  auto fusion = VolumetricFusion::Create(ctx, K, o).value();
  auto rigid = VolumetricFusion::Create(ctx, K, VolumetricFusionOptions::Rigid(o)).value();
  REQUIRE(fusion.Process(frames[0]).ok());
  REQUIRE(rigid.Process(frames[0]).ok());
  const TriangleMesh single = fusion.CanonicalMesh().value();
  int comp1 = 0;
  const double share1 = LargestComponentShare(single, &comp1);
  auto r = fusion.Process(frames[1]);
  REQUIRE(r.ok());
  REQUIRE(rigid.Process(frames[1]).ok());
  CHECK(r->fused);
  CHECK(r->solved);
  const TriangleMesh fused = fusion.CanonicalMesh().value();
  int comp2 = 0;
  const double share2 = LargestComponentShare(fused, &comp2);
  // The deformed model against the second frame's points (both ways), for the non-rigid and the
  // rigid fusion.
  PointCloud target;
  for (int v = 0; v < K.height; ++v)
    for (int u = 0; u < K.width; ++u) {
      const float z = frames[1].depth.at<float>(v, u);
      if (z > 0) target.positions.push_back(K.Unproject(u, v, z).cast<float>());
    }
  SurfaceComparisonOptions co;
  co.max_distance = 0.02;
  co.sample_spacing = 0.001;
  co.completeness_tolerance = 2 * o.voxel_size;
  const auto nr = CompareSurfaces(fusion.DeformedMesh().value(), target, co).value();
  const auto rg = CompareSurfaces(rigid.DeformedMesh().value(), target, co).value();
  const auto self = CompareSurfaces(fused, single.Vertices(), co).value();
  INFO("frame 1 mesh: " << single.num_vertices() << " vertices, " << comp1 << " components, largest " << share1
                        << "; fused: " << fused.num_vertices() << " vertices, " << comp2 << " components, largest " << share2
                        << "; non-rigid vs frame 51: accuracy RMS " << nr.accuracy.rms_mm << " mm, completeness RMS "
                        << nr.completeness.rms_mm << " mm, within 2 voxels " << nr.completeness_fraction
                        << "; rigid: accuracy RMS " << rg.accuracy.rms_mm << " mm, completeness RMS "
                        << rg.completeness.rms_mm << " mm, within " << rg.completeness_fraction
                        << "; fused vs single-frame mesh RMS " << self.accuracy.rms_mm << " mm; nodes " << r->nodes
                        << ", ICP inliers " << r->icp.inliers << ", kept " << r->association.kept << "/" << r->samples);
  CHECK(share2 > 0.9 * share1);            // no split into pieces
  CHECK(comp2 <= comp1 + 5);
  CHECK(nr.accuracy.rms_mm < 1.5 * o.voxel_size * 1e3);
  CHECK(nr.completeness_fraction > 0.9);
  CHECK(nr.accuracy.rms_mm <= rg.accuracy.rms_mm * 1.05);
}
