// Grid deformation field: rest = rigid motion, interpolation, normals, insertion + extrapolation, errors.
#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "nonrigid/nonrigid_synth.hpp"
#include "nrslam/volumetric/grid_deformation_field.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
using Catch::Detail::Approx;

namespace {

GridDeformationFieldOptions SmallBox(double s = 0.006) {
  GridDeformationFieldOptions o;
  o.spacing = s;
  o.bounds_min = {-0.1, -0.1, 0.3};
  o.bounds_max = {0.1, 0.1, 0.7};
  return o;
}

std::vector<Eigen::Vector3f> RandomPoints(int n, std::uint64_t seed, float half = 0.05f) {
  std::mt19937 rng(static_cast<unsigned>(seed));
  std::uniform_real_distribution<float> u(-half, half), z(0.45f, 0.55f);
  std::vector<Eigen::Vector3f> p(n);
  for (auto& x : p) x = {u(rng), u(rng), z(rng)};
  return p;
}

// Sets every node to the rigid motion x -> Q x + c.
void MakeRigid(GridDeformationField& f, const Eigen::Quaternionf& Q, const Eigen::Vector3f& c) {
  std::vector<Float3> pos;
  std::vector<Quat4> rot;
  for (const Float3& g : f.rest_positions()) {
    const Eigen::Vector3f t = Q * ToEigen(g) + c;
    pos.push_back(ToFloat3(t));
    rot.push_back({Q.w(), Q.x(), Q.y(), Q.z()});
  }
  REQUIRE(f.SetNodeState(pos, rot).ok());
}

}  // namespace

TEST_CASE("grid field at rest is the global rigid motion", "[nonrigid][field]") {
  auto f = GridDeformationField::Create(test::CpuContext(), SmallBox()).value();
  const auto pts = RandomPoints(2000, 1);
  auto st = f.InsertNodes(pts);
  REQUIRE(st.ok());
  CHECK(st->inserted > 0);
  CHECK(st->outside == 0);
  const SE3 T(Eigen::Quaterniond(Eigen::AngleAxisd(0.3, Eigen::Vector3d(1, 2, 3).normalized())), Eigen::Vector3d(0.01, -0.02, 0.03));
  f.SetGlobalMotion(T);
  auto out = f.ApplyHost(pts);
  REQUIRE(out.ok());
  CHECK(f.last_apply_stats().uncovered == 0);
  CHECK(f.last_apply_stats().partial == 0);  // fill_cells: every inserted point's cell is complete
  double worst = 0;
  for (std::size_t i = 0; i < pts.size(); ++i)
    worst = std::max(worst, ((*out)[i].cast<double>() - T * pts[i].cast<double>()).norm());
  CHECK(worst < 1e-6);
  // A point outside the lattice moves rigidly and is counted.
  std::vector<Eigen::Vector3f> far = {{0.5f, 0.5f, 0.5f}};
  auto o2 = f.ApplyHost(far);
  REQUIRE(o2.ok());
  CHECK(f.last_apply_stats().uncovered == 1);
  CHECK(((*o2)[0].cast<double>() - T * far[0].cast<double>()).norm() < 1e-6);
}

TEST_CASE("grid field moves points and normals with a rigid node field", "[nonrigid][field]") {
  auto f = GridDeformationField::Create(test::CpuContext(), SmallBox()).value();
  const auto pts = RandomPoints(1500, 2);
  REQUIRE(f.InsertNodes(pts).ok());
  const Eigen::Quaternionf Q(Eigen::AngleAxisf(0.4f, Eigen::Vector3f(0.2f, -1.f, 0.5f).normalized()));
  const Eigen::Vector3f c(0.004f, 0.01f, -0.02f);
  MakeRigid(f, Q, c);
  const SE3 G(Eigen::Quaterniond(Eigen::AngleAxisd(-0.2, Eigen::Vector3d::UnitZ())), Eigen::Vector3d(0, 0.05, 0));
  f.SetGlobalMotion(G);
  std::mt19937 rng(3);
  std::normal_distribution<float> nd;
  std::vector<Eigen::Vector3f> nrm(pts.size());
  for (auto& n : nrm) n = Eigen::Vector3f(nd(rng), nd(rng), nd(rng)).normalized();
  std::vector<Eigen::Vector3f> out_n;
  auto out = f.ApplyHost(pts, &out_n, nrm);
  REQUIRE(out.ok());
  const Eigen::Quaternionf Gq = G.rotation().cast<float>();
  double worst_p = 0, worst_n = 0;
  for (std::size_t i = 0; i < pts.size(); ++i) {
    const Eigen::Vector3f expect = Gq * (Q * pts[i] + c) + G.translation().cast<float>();
    worst_p = std::max(worst_p, static_cast<double>(((*out)[i] - expect).norm()));
    worst_n = std::max(worst_n, static_cast<double>((out_n[i] - Gq * (Q * nrm[i])).norm()));
  }
  CHECK(worst_p < 2e-6);
  CHECK(worst_n < 1e-5);
}

TEST_CASE("grid field interpolates trilinearly inside a cell", "[nonrigid][field]") {
  auto f = GridDeformationField::Create(test::CpuContext(), SmallBox(0.01)).value();
  // One cell: corners at lattice (10..11, 10..11, 20..21).
  const Eigen::Vector3f x(-0.1f + 0.1037f, -0.1f + 0.1062f, 0.3f + 0.2021f);
  REQUIRE(f.ActivateCells(std::vector<Eigen::Vector3f>{x}).ok());
  REQUIRE(f.num_nodes() == 8);
  // Displace one corner (lattice 11, 10, 50) by +1 mm in y: the point moves by its weight.
  std::vector<Float3> pos = f.positions();
  const int k = f.NodeAt({11, 10, 20});
  REQUIRE(k >= 0);
  pos[static_cast<std::size_t>(k)].y += 0.001f;
  REQUIRE(f.SetNodeState(pos, f.rotations()).ok());
  auto out = f.ApplyHost(std::vector<Eigen::Vector3f>{x});
  REQUIRE(out.ok());
  const double ax = 0.37, ay = 0.62, az = 0.21;
  const double w = ax * (1 - ay) * (1 - az);
  CHECK((*out)[0].y() - x.y() == Approx(0.001 * w).margin(2e-7));
  CHECK((*out)[0].x() == Approx(x.x()).margin(1e-7));
}

TEST_CASE("grid field inserts by the distance rule and extrapolates new nodes", "[nonrigid][field]") {
  auto o = SmallBox();
  o.fill_cells = false;
  o.insertion_distance = 0.0205;
  auto f = GridDeformationField::Create(test::CpuContext(), o).value();
  // Points along a line 1 mm apart: only every 21st triggers (the seed's pouring-rate rule).
  std::vector<Eigen::Vector3f> line;
  for (int i = 0; i < 100; ++i) line.emplace_back(-0.05f + 0.001f * i, 0.0013f, 0.5021f);
  auto st = f.InsertNodes(line);
  REQUIRE(st.ok());
  CHECK(st->trigger_points == 5);  // x = -0.05, -0.029, -0.008, 0.013, 0.034
  CHECK(st->extrapolated == 0);
  // Make the field rigid, then grow it: new nodes must continue the rigid motion exactly.
  const Eigen::Quaternionf Q(Eigen::AngleAxisf(0.25f, Eigen::Vector3f(1, 1, 0).normalized()));
  const Eigen::Vector3f c(0.003f, -0.002f, 0.001f);
  auto o2 = SmallBox();
  auto g = GridDeformationField::Create(test::CpuContext(), o2).value();
  REQUIRE(g.InsertNodes(RandomPoints(500, 4, 0.02f)).ok());
  const int before = g.num_nodes();
  MakeRigid(g, Q, c);
  auto grow = RandomPoints(500, 5, 0.03f);
  auto st2 = g.InsertNodes(grow);
  REQUIRE(st2.ok());
  REQUIRE(st2->inserted > 0);
  CHECK(g.num_nodes() == before + st2->inserted);
  CHECK(st2->extrapolated > 0);
  int checked = 0;
  for (int j = before; j < g.num_nodes(); ++j) {
    const Eigen::Vector3f gj = ToEigen(g.rest_positions()[j]);
    const Eigen::Vector3f tj = ToEigen(g.positions()[j]);
    const Quat4 q = g.rotations()[j];
    if (tj == gj) continue;  // no active neighbour within reach: rest pose
    ++checked;
    REQUIRE((tj - (Q * gj + c)).norm() < 1e-5f);
    REQUIRE(std::abs(std::abs(q.w * Q.w() + q.x * Q.x() + q.y * Q.y() + q.z * Q.z()) - 1.f) < 1e-5f);
  }
  CHECK(checked == st2->extrapolated);
}

TEST_CASE("grid field rejects bad input with typed errors", "[nonrigid][field]") {
  GridDeformationFieldOptions o;
  o.spacing = -1;
  CHECK(o.Validate().code() == StatusCode::kInvalidArgument);
  CHECK(o.Validate().message().find("spacing") != std::string::npos);
  o = {};
  o.bounds_max.x() = o.bounds_min.x();
  CHECK(o.Validate().code() == StatusCode::kInvalidArgument);
  o = {};
  o.spacing = 1e-4;  // 1 m box at 0.1 mm: too many lattice points
  CHECK(o.Validate().message().find("max_lattice_points") != std::string::npos);
  CHECK(GridDeformationField::Create(Context(), {}).status().code() == StatusCode::kInvalidArgument);

  auto f = GridDeformationField::Create(test::CpuContext(), SmallBox()).value();
  std::vector<Eigen::Vector3f> bad = {{0.f, 0.f, 0.5f}, {NAN, 0.f, 0.5f}};
  auto st = f.InsertNodes(bad);
  CHECK(st.status().code() == StatusCode::kInvalidArgument);
  CHECK(st.status().message().find("point 1") != std::string::npos);
  auto a = f.ApplyHost(bad);
  CHECK(a.status().code() == StatusCode::kInvalidArgument);
  CHECK(a.status().message().find("point 1") != std::string::npos);
  std::vector<Eigen::Vector3f> n1 = {{0, 0, 1}};
  std::vector<Eigen::Vector3f> on;
  CHECK(f.ApplyHost(bad, &on, n1).status().code() == StatusCode::kInvalidArgument);
  std::vector<Float3> wrong(3);
  std::vector<Quat4> wq(3);
  CHECK(f.SetNodeState(wrong, wq).code() == StatusCode::kInvalidArgument);
  auto pb = Buffer<Float3>::Create(test::CpuContext(), 4).value();
  CHECK(f.Apply(pb, pb).code() == StatusCode::kInvalidArgument);  // aliasing
}
