// TSDF volume: analytic scenes (sphere, plane) integrated from synthetic depth maps; marching
// cubes against the analytic surface; colour and a linear temperature field at vertices; rigid
// vs warped equivalence; bad inputs.
#include <catch2/catch.hpp>

#include <cstdio>
#include <filesystem>
#include <map>
#include <random>

#include "support/test_support.hpp"
#include "volumetric/volume_test_util.hpp"

using namespace nrslam;
using Catch::Detail::Approx;

namespace {

constexpr double kVoxel = 0.001;
constexpr double kRadius = 0.02;

TsdfVolumeOptions SphereVolumeOptions() {
  auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d::Constant(-0.0305), Eigen::Vector3d::Constant(0.0305), kVoxel);
  o.truncation_voxels = 4;
  return o;
}

test::Scene ColouredSphere() {
  test::Scene s = test::SphereScene(Eigen::Vector3d::Zero(), kRadius);
  s.r = [](const Eigen::Vector3d& p) { return 128 + 2000 * p.x(); };
  s.g = [](const Eigen::Vector3d& p) { return 128 + 2000 * p.y(); };
  s.b = [](const Eigen::Vector3d& p) { return 128 + 2000 * p.z(); };
  s.temperature = [](const Eigen::Vector3d& p) { return 1200 + 2000 * p.x() + 1000 * p.y() - 500 * p.z(); };
  return s;
}

TsdfVolume IntegratedSphere(const Context& ctx) {
  auto vol = TsdfVolume::Create(ctx, SphereVolumeOptions()).value();
  const auto scene = ColouredSphere();
  for (const SE3& pose : test::AroundViews(Eigen::Vector3d::Zero(), 0.12)) {
    auto st = vol.Integrate(test::Render(scene, test::SmallCamera(), pose));
    REQUIRE(st.ok());
  }
  return vol;
}

// Directed edge counts: a closed, consistently oriented mesh has every directed edge once and its
// reverse once.
std::size_t OpenEdges(const TriangleMesh& m) {
  std::map<std::pair<int, int>, int> e;
  for (const auto& t : m.triangles)
    for (int k = 0; k < 3; ++k) e[{t[k], t[(k + 1) % 3]}] += 1;
  std::size_t bad = 0;
  for (const auto& [k, n] : e) {
    auto it = e.find({k.second, k.first});
    if (n != 1 || it == e.end() || it->second != 1) ++bad;
  }
  return bad;
}

}  // namespace

TEST_CASE("volume: sphere from 14 views -> closed marching-cubes surface within a fraction of a voxel",
          "[volumetric][cpu]") {
  auto vol = IntegratedSphere(test::CpuContext());
  auto mesh = vol.ExtractMesh();
  REQUIRE(mesh.ok());
  REQUIRE(mesh->Validate().ok());
  REQUIRE(mesh->num_triangles() > 5000);
  double sum = 0, sum2 = 0, worst = 0, worst_normal = 1, bias = 0;
  for (std::size_t i = 0; i < mesh->num_vertices(); ++i) {
    const Eigen::Vector3d p = mesh->positions[i].cast<double>();
    bias += (p.norm() - kRadius) / kVoxel;
    const double e = std::abs(p.norm() - kRadius) / kVoxel;
    sum += e;
    sum2 += e * e;
    worst = std::max(worst, e);
    worst_normal = std::min(worst_normal, static_cast<double>(mesh->normals[i].dot(mesh->positions[i].normalized())));
  }
  const double n = static_cast<double>(mesh->num_vertices());
 INFO("vertices " << n << " mean r - R " << bias / n << " voxel, mean |r - R| " << sum / n << " voxel, rms " << std::sqrt(sum2 / n) << ", max " << worst
                   << ", min normal . radial " << worst_normal);
  // Projective TSDF on a curved surface: a small outward bias (measured +0.075 voxel on this
  // 20-voxel sphere, 14 views), mean |error| 0.1 voxel, rms 0.13, max 0.57.
  CHECK(std::abs(bias / n) < 0.12);
  CHECK(sum / n < 0.15);
  CHECK(std::sqrt(sum2 / n) < 0.2);
  CHECK(worst < 0.75);
  CHECK(worst_normal > 0.95);
  // Triangles wind counter-clockwise seen from outside.
  std::size_t inward = 0;
  for (const auto& t : mesh->triangles) {
    const Eigen::Vector3f a = mesh->positions[t[0]], b = mesh->positions[t[1]], c = mesh->positions[t[2]];
    if ((b - a).cross(c - a).dot(a + b + c) <= 0) ++inward;
  }
  CHECK(inward == 0);
  CHECK(OpenEdges(*mesh) == 0);
}

TEST_CASE("volume: colour and a linear temperature field are reproduced at the vertices", "[volumetric][cpu]") {
  auto vol = IntegratedSphere(test::CpuContext());
  auto mesh = vol.ExtractMesh().value();
  const auto scene = ColouredSphere();
  const auto& temp = mesh.scalars.at("temperature");
  double col_sum = 0, col_max = 0, t_sum = 0, t_max = 0;
  for (std::size_t i = 0; i < mesh.num_vertices(); ++i) {
    // Compare with the field at the nearest point of the true surface.
    const Eigen::Vector3d p = mesh.positions[i].cast<double>().normalized() * kRadius;
    const double er = std::abs(mesh.colors[i].r - scene.r(p));
    const double eg = std::abs(mesh.colors[i].g - scene.g(p));
    const double eb = std::abs(mesh.colors[i].b - scene.b(p));
    const double ec = std::max({er, eg, eb});
    col_sum += ec;
    col_max = std::max(col_max, ec);
    const double et = std::abs(temp[i] - scene.temperature(p));
    t_sum += et;
    t_max = std::max(t_max, et);
  }
  const double n = static_cast<double>(mesh.num_vertices());
  INFO("colour error mean " << col_sum / n << " max " << col_max << " grey levels; temperature error mean " << t_sum / n
                            << " max " << t_max << " deg C (fields change 2 levels / 2 deg C per mm)");
  CHECK(col_sum / n < 1.5);
  CHECK(col_max < 6);
  CHECK(t_sum / n < 1.0);
  CHECK(t_max < 4.0);
}

TEST_CASE("volume: a frontal plane is reproduced to rounding (sdf linear along the rays)", "[volumetric][cpu]") {
  auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d(-0.02, -0.015, 0.09), Eigen::Vector3d(0.02, 0.015, 0.11), kVoxel);
  auto vol = TsdfVolume::Create(test::CpuContext(), o).value();
  const double z0 = 0.10037;  // off the voxel centres
  test::Scene s = test::PlaneScene(Eigen::Vector3d::UnitZ(), z0);
  s.temperature = [](const Eigen::Vector3d& p) { return 1400 + 3000 * p.x() - 1000 * p.y(); };
  const auto k = test::SmallCamera(320, 240, 300);
  for (int i = 0; i < 3; ++i) {
    const SE3 pose(Eigen::Quaterniond::Identity(), Eigen::Vector3d(0.001 * i, -0.0007 * i, 0));
    auto st = vol.Integrate(test::Render(s, k, pose));
    REQUIRE(st.ok());
    CHECK(st->voxels_updated > 0);
    if (i == 0) CHECK(st->voxels_new == st->voxels_updated);
  }
  auto mesh = vol.ExtractMesh().value();
  REQUIRE(mesh.num_triangles() > 1000);
  double worst = 0, worst_t = 0;
  const auto& temp = mesh.scalars.at("temperature");
  for (std::size_t i = 0; i < mesh.num_vertices(); ++i) {
    worst = std::max(worst, std::abs(mesh.positions[i].z() - z0) / kVoxel);
    const Eigen::Vector3d p = mesh.positions[i].cast<double>();
    worst_t = std::max(worst_t, std::abs(temp[i] - s.temperature(p)));
    REQUIRE(mesh.normals[i].z() < -0.999f);  // towards the camera (the +D side)
  }
  INFO("max |z - z0| " << worst << " voxel; max temperature error " << worst_t << " deg C");
  CHECK(worst < 0.01);
  // The thermal image samples the field at the nearest pixel (0.33 mm footprint, 3 deg C per mm).
  CHECK(worst_t < 1.5);
  // Voxels beyond the truncation band stay unobserved (no free-space carving).
  auto h = vol.ToHost().value();
  const float trunc = static_cast<float>(o.truncation());
  std::size_t in_band = 0, outside_observed = 0;
  for (int z = 0; z < o.dims[2]; ++z) {
    const float dz = static_cast<float>(z0) - vol.VoxelCentre(o.dims[0] / 2, o.dims[1] / 2, z).z();
    const std::size_t i = o.dims[0] / 2 + o.dims[0] * (o.dims[1] / 2 + static_cast<std::size_t>(o.dims[1]) * z);
    if (std::abs(dz) < trunc * 0.99f) {
      ++in_band;
      CHECK(h.weight[i] == Approx(3));
      CHECK(h.tsdf[i] == Approx(dz / trunc).margin(1e-5));
    } else if (std::abs(dz) > trunc * 1.01f && h.weight[i] > 0) {
      ++outside_observed;
    }
  }
  CHECK(in_band == 8);
  CHECK(outside_observed == 0);
  // Sampling the channel with the tetrahedral shape functions reproduces the linear field.
  std::vector<Eigen::Vector3f> q;
  for (int i = 0; i < 50; ++i) q.emplace_back(-0.01f + 0.0004f * i, 0.005f - 0.0002f * i, static_cast<float>(z0));
  auto sampled = vol.SampleChannel("temperature", q).value();
  for (std::size_t i = 0; i < q.size(); ++i) {
    REQUIRE(std::isfinite(sampled[i]));
    CHECK(sampled[i] == Approx(s.temperature(q[i].cast<double>())).margin(1.5));
  }
  // Outside the grid: NaN.
  auto out = vol.SampleChannel("temperature", {Eigen::Vector3f(1, 1, 1)}).value();
  CHECK(std::isnan(out[0]));
}

TEST_CASE("volume: identity warp = no warp; a rigid warp = the equivalent camera pose", "[volumetric][cpu]") {
  const Context ctx = test::CpuContext();
  const auto scene = ColouredSphere();
  const auto k = test::SmallCamera();
  const auto views = test::AroundViews(Eigen::Vector3d::Zero(), 0.12);
  auto a = TsdfVolume::Create(ctx, SphereVolumeOptions()).value();
  auto b = TsdfVolume::Create(ctx, SphereVolumeOptions()).value();
  auto c = TsdfVolume::Create(ctx, SphereVolumeOptions()).value();
  const test::RigidTestWarp identity{SE3::Identity()};
  // S(x) = Q x + s moves the object; a camera at S T sees the moved object as T sees the canonical
  // one, so integrating the images of T through S with pose S T must give the rigid result.
  const SE3 S(Eigen::Quaterniond(Eigen::AngleAxisd(0.3, Eigen::Vector3d(1, 2, 3).normalized())),
              Eigen::Vector3d(0.004, -0.002, 0.003));
  const test::RigidTestWarp rigid{S};
  for (int i = 0; i < 4; ++i) {
    const SE3 T = views[i];
    const auto frame = test::Render(scene, k, T);
    REQUIRE(a.Integrate(frame).ok());
    REQUIRE(b.Integrate(frame, &identity).ok());
    RgbdObservation moved = frame;
    moved.T_world_camera = S * T;
    REQUIRE(c.Integrate(moved, &rigid).ok());
  }
  auto ha = a.ToHost().value(), hb = b.ToHost().value(), hc = c.ToHost().value();
  CHECK(ha.tsdf == hb.tsdf);
  CHECK(ha.weight == hb.weight);
  CHECK(ha.channels == hb.channels);
  std::size_t observed = 0, weight_diff = 0;
  double max_d = 0;
  for (std::size_t i = 0; i < ha.tsdf.size(); ++i) {
    if (ha.weight[i] > 0) ++observed;
    if (ha.weight[i] != hc.weight[i]) {
      ++weight_diff;
      continue;
    }
    if (ha.weight[i] > 0) max_d = std::max(max_d, static_cast<double>(std::abs(ha.tsdf[i] - hc.tsdf[i])));
  }
  INFO("observed " << observed << ", weight differs at " << weight_diff << ", max |dD| " << max_d);
  // Rounding of the rotated voxel positions may move a voxel across a pixel or band border.
  CHECK(weight_diff < observed / 200);
  CHECK(max_d < 1e-3);
}

TEST_CASE("volume: warped mesh extraction moves vertices and normals", "[volumetric][cpu]") {
  auto vol = IntegratedSphere(test::CpuContext());
  const SE3 S(Eigen::Quaterniond(Eigen::AngleAxisd(0.5, Eigen::Vector3d::UnitZ())), Eigen::Vector3d(0.01, 0, 0));
  const test::RigidTestWarp warp{S};
  auto m0 = vol.ExtractMesh().value();
  auto m1 = vol.ExtractMesh({}, &warp).value();
  REQUIRE(m0.num_vertices() == m1.num_vertices());
  for (std::size_t i = 0; i < m0.num_vertices(); i += 97) {
    const Eigen::Vector3d p = S * m0.positions[i].cast<double>();
    CHECK((m1.positions[i].cast<double>() - p).norm() < 1e-6);
    const Eigen::Vector3d nn = S.rotation_matrix() * m0.normals[i].cast<double>();
    CHECK((m1.normals[i].cast<double>() - nn).norm() < 1e-5);
  }
}

TEST_CASE("volume: new voxels take the channel's initial value; thermal frames average in", "[volumetric][cpu]") {
  auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d(-0.01, -0.01, 0.095), Eigen::Vector3d(0.01, 0.01, 0.105), kVoxel);
  CHECK(o.channels.size() == 1);
  CHECK(o.channels[0].name == "temperature");
  CHECK(*o.channels[0].initial_value == Approx(DefaultPouringTemperatureC()));
  auto vol = TsdfVolume::Create(test::CpuContext(), o).value();
  test::Scene s = test::PlaneScene(Eigen::Vector3d::UnitZ(), 0.1);
  const auto k = test::SmallCamera();
  REQUIRE(vol.Integrate(test::Render(s, k, SE3::Identity())).ok());  // no thermal
  auto h = vol.ToHost().value();
  for (std::size_t i = 0; i < h.weight.size(); ++i)
    if (h.weight[i] > 0) REQUIRE(h.channels[0][i] == Approx(DefaultPouringTemperatureC()));
  s.temperature = [](const Eigen::Vector3d&) { return 1000.0; };
  REQUIRE(vol.Integrate(test::Render(s, k, SE3::Identity())).ok());
  h = vol.ToHost().value();
  for (std::size_t i = 0; i < h.weight.size(); ++i)
    if (h.weight[i] > 0) REQUIRE(h.channels[0][i] == Approx((DefaultPouringTemperatureC() + 1000.0) / 2).epsilon(1e-5));
  // A model on the host, and a fill on the backend.
  REQUIRE(vol.SetChannelFromModel("temperature", [](const Eigen::Vector3f& x, float, float) { return 500.0f + 1000.0f * x.x(); }).ok());
  h = vol.ToHost().value();
  for (int x = 0; x < o.dims[0]; ++x) {
    const std::size_t i = x + o.dims[0] * (o.dims[1] / 2 + static_cast<std::size_t>(o.dims[1]) * (o.dims[2] / 2));
    if (h.weight[i] > 0) CHECK(h.channels[0][i] == Approx(500.0 + 1000.0 * vol.VoxelCentre(x, 0, 0).x()));
  }
  REQUIRE(vol.FillChannel("temperature", 25.0f).ok());
  h = vol.ToHost().value();
  std::size_t unobserved_zero = 0;
  for (std::size_t i = 0; i < h.weight.size(); ++i) {
    if (h.weight[i] > 0) REQUIRE(h.channels[0][i] == 25.0f);
    else unobserved_zero += h.channels[0][i] == 0.0f ? 1 : 0;
  }
  CHECK(unobserved_zero > 0);
  REQUIRE(vol.Reset().ok());
  h = vol.ToHost().value();
  for (std::size_t i = 0; i < h.weight.size(); ++i) REQUIRE((h.weight[i] == 0 && h.tsdf[i] == 1));
}

TEST_CASE("volume: a channel follows a changing measurement with its own weight cap", "[volumetric][cpu]") {
  // 10 frames at 100 deg C, then 3 at 700 deg C: the geometry keeps averaging (W = 13), the
  // temperature is an exponential moving average with memory channel_max_weight.
  for (float cap : {1.0f, 4.0f, 64.0f}) {
    auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d(-0.01, -0.01, 0.095), Eigen::Vector3d(0.01, 0.01, 0.105), kVoxel);
    o.channel_max_weight = cap;
    auto vol = TsdfVolume::Create(test::CpuContext(), o).value();
    test::Scene s = test::PlaneScene(Eigen::Vector3d::UnitZ(), 0.1);
    const auto k = test::SmallCamera();
    s.temperature = [](const Eigen::Vector3d&) { return 100.0; };
    for (int f = 0; f < 10; ++f) REQUIRE(vol.Integrate(test::Render(s, k, SE3::Identity())).ok());
    s.temperature = [](const Eigen::Vector3d&) { return 700.0; };
    for (int f = 0; f < 3; ++f) REQUIRE(vol.Integrate(test::Render(s, k, SE3::Identity())).ok());
    // Expected value of a voxel observed in all 13 frames.
    double v = 0;
    for (int f = 0; f < 13; ++f) {
      const double w = std::min<double>(f, cap);
      v = (v * w + (f < 10 ? 100.0 : 700.0)) / (w + 1);
    }
    const auto h = vol.ToHost().value();
    std::size_t checked = 0;
    for (std::size_t i = 0; i < h.weight.size(); ++i) {
      if (h.weight[i] != 13.0f) continue;
      REQUIRE(h.channels[0][i] == Approx(v).epsilon(1e-4));
      ++checked;
    }
    REQUIRE(checked > 50);
    if (cap == 1.0f) CHECK(v > 620);           // 700 - 600 / 8
    if (cap == 64.0f) CHECK(v < 250);          // the plain average of all 13: 238
  }
}

TEST_CASE("volume: mesh PLY export carries a temperature vertex property", "[volumetric][cpu][io]") {
  auto vol = IntegratedSphere(test::CpuContext());
  auto mesh = vol.ExtractMesh().value();
  const auto path = (std::filesystem::temp_directory_path() / "nrslam_volume_mesh_test.ply").string();
  REQUIRE(io::WriteMeshPly(path, mesh).ok());
  std::vector<io::Triangle> faces;
  auto back = io::ReadPly(path, &faces);
  REQUIRE(back.ok());
  CHECK(back->size() == mesh.num_vertices());
  CHECK(faces.size() == mesh.num_triangles());
  REQUIRE(back->scalars.count("temperature") == 1);
  CHECK(back->scalars.at("temperature")[10] == mesh.scalars.at("temperature")[10]);
  CHECK(back->has_colors());
  CHECK(back->has_normals());
  std::remove(path.c_str());
  // Bad meshes are refused before writing.
  TriangleMesh bad = mesh;
  bad.triangles[0][1] = static_cast<int>(bad.num_vertices());
  auto st = io::WriteMeshPly(path, bad);
  CHECK(st.code() == StatusCode::kInvalidArgument);
  CHECK(st.message().find("triangle 0") != std::string::npos);
  CHECK(!std::filesystem::exists(path));
}

TEST_CASE("volume: an empty volume gives an empty mesh", "[volumetric][cpu]") {
  auto vol = TsdfVolume::Create(test::CpuContext(), SphereVolumeOptions()).value();
  auto mesh = vol.ExtractMesh();
  REQUIRE(mesh.ok());
  CHECK(mesh->empty());
}

namespace {
class FailingWarp : public SpaceWarp {
 public:
  explicit FailingWarp(bool fail) : fail_(fail) {}
  Status Apply(const Buffer<Float3>& points, Buffer<Float3>& out, const Buffer<Float3>*, Buffer<Float3>*) const override {
    if (fail_) return OutOfRange("test warp: point outside the field");
    return out.Resize(points.size() / 2);
  }
  bool fail_;
};
}  // namespace

TEST_CASE("volume: bad options and frames give typed errors naming the problem", "[volumetric][cpu]") {
  const Context ctx = test::CpuContext();
  auto expect = [](const Status& s, StatusCode code, const std::string& needle) {
    INFO(s.ToString());
    CHECK(s.code() == code);
    CHECK(s.message().find(needle) != std::string::npos);
  };
  {
    TsdfVolumeOptions o;
    o.voxel_size = -1;
    expect(o.Validate(), StatusCode::kInvalidArgument, "voxel_size");
    o = TsdfVolumeOptions();
    o.dims[1] = 1;
    expect(o.Validate(), StatusCode::kInvalidArgument, "dims[1]");
    o = TsdfVolumeOptions();
    o.truncation_voxels = 0.5;
    expect(o.Validate(), StatusCode::kInvalidArgument, "truncation_voxels");
    o = TsdfVolumeOptions();
    o.max_weight = 0;
    expect(o.Validate(), StatusCode::kInvalidArgument, "max_weight");
    o = TsdfVolumeOptions();
    o.channel_max_weight = 0;
    expect(o.Validate(), StatusCode::kInvalidArgument, "channel_max_weight");
    o.channel_max_weight = std::nan("");
    expect(o.Validate(), StatusCode::kInvalidArgument, "channel_max_weight");
    o = TsdfVolumeOptions();
    o.channels.push_back({"temperature", {}});
    expect(o.Validate(), StatusCode::kInvalidArgument, "duplicate");
    o = TsdfVolumeOptions();
    o.channels[0].name = "red";
    expect(o.Validate(), StatusCode::kInvalidArgument, "reserved");
    o = TsdfVolumeOptions();
    o.thermal_channel = "heat";
    expect(o.Validate(), StatusCode::kInvalidArgument, "thermal_channel");
    o = TsdfVolumeOptions();
    o.origin.x() = std::nan("");
    expect(o.Validate(), StatusCode::kInvalidArgument, "origin[0]");
    o = TsdfVolumeOptions();
    o.dims = {1000, 1000, 1000};
    expect(o.Validate(), StatusCode::kInvalidArgument, "715 million");
    o.dims = {600, 600, 600};
    expect(o.Validate(), StatusCode::kInvalidArgument, "max_memory_bytes");
    expect(TsdfVolume::Create(ctx, o).status(), StatusCode::kInvalidArgument, "max_memory_bytes");
    expect(TsdfVolume::Create(Context(), TsdfVolumeOptions()).status(), StatusCode::kInvalidArgument, "Context");
    MeshExtractionOptions m;
    m.min_weight = 0;
    expect(m.Validate(), StatusCode::kInvalidArgument, "min_weight");
  }
  auto vol = TsdfVolume::Create(ctx, SphereVolumeOptions()).value();
  const auto good = test::Render(ColouredSphere(), test::SmallCamera(), test::AroundViews(Eigen::Vector3d::Zero(), 0.12)[0]);
  {
    RgbdObservation f = good;
    f.depth = cv::Mat();
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "depth image is empty");
    f = good;
    f.depth = cv::Mat(good.depth.size(), CV_16UC1, cv::Scalar(0));
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "CV_32FC1");
    f = good;
    f.intrinsics.width = 100;
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "intrinsics say");
    f = good;
    f.color = cv::Mat(good.depth.size(), CV_8UC1, cv::Scalar(0));
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "CV_8UC3");
    f = good;
    f.thermal = cv::Mat(10, 10, CV_32FC1, cv::Scalar(0));
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "thermal is 10x10");
    f = good;
    f.intrinsics.fx = -1;
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "intrinsics");
    f = good;
    Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
    f.T_world_camera = SE3(Eigen::Quaterniond(R), Eigen::Vector3d(std::nan(""), 0, 0));
    expect(vol.Integrate(f).status(), StatusCode::kInvalidArgument, "T_world_camera");
    const FailingWarp fails(true), short_out(false);
    expect(vol.Integrate(good, &fails).status(), StatusCode::kOutOfRange, "warp");
    expect(vol.Integrate(good, &short_out).status(), StatusCode::kInternal, "points for");
  }
  // Nothing was integrated by the failed calls.
  auto h = vol.ToHost().value();
  for (float w : h.weight) REQUIRE(w == 0);
  // NaN and negative depth are no observations, never garbage.
  {
    RgbdObservation f = good;
    f.depth = good.depth.clone();
    f.depth.setTo(cv::Scalar(std::nan("")));
    f.depth.at<float>(5, 5) = -1;
    auto st = vol.Integrate(f);
    REQUIRE(st.ok());
    CHECK(st->voxels_updated == 0);
  }
  expect(vol.SampleChannel("heat", {}).status(), StatusCode::kNotFound, "heat");
  expect(vol.FillChannel("heat", 1), StatusCode::kNotFound, "heat");
  expect(vol.FillChannel("temperature", std::nanf("")), StatusCode::kInvalidArgument, "finite");
  expect(vol.SetChannelFromModel("heat", [](const Eigen::Vector3f&, float v, float) { return v; }), StatusCode::kNotFound, "heat");
}

TEST_CASE("volume: a rough random surface gives an oriented edge-manifold mesh (all case types)", "[volumetric][cpu]") {
  auto o = TsdfVolumeOptions::FromBounds(Eigen::Vector3d(-0.02, -0.015, 0.09), Eigen::Vector3d(0.02, 0.015, 0.11), kVoxel);
  o.truncation_voxels = 1.5;  // a thin band: many cells with mixed and ambiguous corner signs
  auto vol = TsdfVolume::Create(test::CpuContext(), o).value();
  const auto k = test::SmallCamera(320, 240, 300);
  std::mt19937 rng(11);
  std::uniform_real_distribution<float> u(-0.003f, 0.003f);
  for (int frame = 0; frame < 3; ++frame) {
    RgbdObservation f;
    f.intrinsics = k;
    f.depth = cv::Mat(k.height, k.width, CV_32FC1);
    for (int v = 0; v < k.height; v += 2)
      for (int x = 0; x < k.width; x += 2) {
        const float d = 0.1f + u(rng);
        for (int dv = 0; dv < 2; ++dv)
          for (int du = 0; du < 2; ++du) f.depth.at<float>(v + dv, x + du) = d;
      }
    REQUIRE(vol.Integrate(f).ok());
  }
  auto mesh = vol.ExtractMesh().value();
  REQUIRE(mesh.Validate().ok());
  REQUIRE(mesh.num_triangles() > 5000);
  std::map<std::pair<int, int>, int> e;
  std::size_t degenerate = 0;
  for (const auto& t : mesh.triangles) {
    if (t[0] == t[1] || t[1] == t[2] || t[0] == t[2]) ++degenerate;
    for (int j = 0; j < 3; ++j) e[{t[j], t[(j + 1) % 3]}] += 1;
  }
  std::size_t repeated = 0;
  for (const auto& [key, n] : e) repeated += n > 1 ? 1 : 0;
  INFO("triangles " << mesh.num_triangles() << ", directed edges used twice " << repeated);
  CHECK(degenerate == 0);
  CHECK(repeated == 0);
}
