// CPU vs CUDA equivalence of the volumetric non-rigid tracker: field warp, projective ICP, dense
// association and the Gauss-Newton / PCG solver (the CPU runs the same algorithm and is the
// oracle; device scatters and reductions sum in another order, so values agree to rounding).
#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "nonrigid/nonrigid_synth.hpp"
#include "nrslam/volumetric/dense_association.hpp"
#include "nrslam/volumetric/nonrigid_solver.hpp"
#include "nrslam/volumetric/projective_icp.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

GridDeformationFieldOptions Box() {
  GridDeformationFieldOptions o;
  o.spacing = 0.006;
  o.bounds_min = {-0.1, -0.1, 0.35};
  o.bounds_max = {0.1, 0.1, 0.65};
  return o;
}

struct Scene {
  CameraIntrinsics K = test::SmallCamera(320, 240);
  std::vector<float> depth;
  std::vector<Eigen::Vector3f> p, n;
  Scene() {
    test::BumpySurface s;
    depth = s.Render(K);
    s.Sample(100, 0.05, &p, &n);
  }
};

// A field with a random smooth node state on both backends.
void RandomState(const std::vector<Float3>& rest, std::vector<Float3>* pos, std::vector<Quat4>* rot) {
  std::mt19937 rng(5);
  std::normal_distribution<float> nd(0.f, 1.f);
  pos->clear();
  rot->clear();
  for (const Float3& g : rest) {
    pos->push_back({g.x + 0.001f * std::sin(g.x / 0.02f), g.y + 0.001f * nd(rng), g.z + 0.002f * std::cos(g.y / 0.03f)});
    Eigen::Quaternionf q(Eigen::AngleAxisf(0.1f * nd(rng), Eigen::Vector3f(nd(rng), nd(rng), nd(rng)).normalized()));
    rot->push_back({q.w(), q.x(), q.y(), q.z()});
  }
}

}  // namespace

TEST_CASE("grid field warp: cuda matches cpu", "[cuda][nonrigid]") {
  Scene sc;
  auto fc = GridDeformationField::Create(test::CpuContext(), Box()).value();
  auto fg = GridDeformationField::Create(test::CudaContext(), Box()).value();
  // Insert part of the points so that some cells are partial or uncovered.
  std::vector<Eigen::Vector3f> half(sc.p.begin(), sc.p.begin() + sc.p.size() / 2);
  REQUIRE(fc.InsertNodes(half).ok());
  REQUIRE(fg.InsertNodes(half).ok());
  REQUIRE(fc.num_nodes() == fg.num_nodes());
  std::vector<Float3> pos;
  std::vector<Quat4> rot;
  RandomState(fc.rest_positions(), &pos, &rot);
  REQUIRE(fc.SetNodeState(pos, rot).ok());
  REQUIRE(fg.SetNodeState(pos, rot).ok());
  const SE3 G(Eigen::Quaterniond(Eigen::AngleAxisd(0.2, Eigen::Vector3d(0, 1, 1).normalized())), Eigen::Vector3d(0.01, 0, 0.02));
  fc.SetGlobalMotion(G);
  fg.SetGlobalMotion(G);
  std::vector<Eigen::Vector3f> nc, ng;
  auto oc = fc.ApplyHost(sc.p, &nc, sc.n).value();
  auto og = fg.ApplyHost(sc.p, &ng, sc.n).value();
  CHECK(fc.last_apply_stats().partial == fg.last_apply_stats().partial);
  CHECK(fc.last_apply_stats().uncovered == fg.last_apply_stats().uncovered);
  CHECK(fc.last_apply_stats().uncovered > 0);
  for (std::size_t i = 0; i < sc.p.size(); ++i) {
    REQUIRE((oc[i] - og[i]).norm() < 1e-6f);
    REQUIRE((nc[i] - ng[i]).norm() < 1e-5f);
  }
}

TEST_CASE("projective ICP and dense association: cuda matches cpu", "[cuda][nonrigid]") {
  Scene sc;
  const SE3 T(Eigen::Quaterniond(Eigen::AngleAxisd(0.04, Eigen::Vector3d(1, 0.5, 0).normalized())), Eigen::Vector3d(0.004, 0.002, -0.006));
  const SE3 Ti = T.inverse();
  std::vector<Eigen::Vector3f> pm, nm;
  for (std::size_t i = 0; i < sc.p.size(); ++i) {
    pm.push_back((Ti * sc.p[i].cast<double>()).cast<float>());
    nm.push_back((Ti.rotation() * sc.n[i].cast<double>()).cast<float>());
  }
  IcpResult res[2];
  DenseAssociationStats st[2];
  std::vector<DenseMatch> mm[2];
  for (int b = 0; b < 2; ++b) {
    const Context ctx = b == 0 ? test::CpuContext() : test::CudaContext();
    auto P = Buffer<Float3>::FromHost(ctx, test::AsF3(pm)).value();
    auto N = Buffer<Float3>::FromHost(ctx, test::AsF3(nm)).value();
    auto D = Buffer<float>::FromHost(ctx, sc.depth).value();
    auto r = ProjectiveIcp::Create(ctx).value().Align(P, N, D, sc.K);
    REQUIRE(r.ok());
    res[b] = *r;
    Buffer<DenseMatch> out;
    auto s = DenseAssociation::Create(ctx).value().Associate(P, N, D, sc.K, T, out);
    REQUIRE(s.ok());
    st[b] = *s;
    mm[b] = out.ToHost().value();
  }
  CHECK(res[1].pose.AngleTo(T) < 1e-3 * M_PI / 180 * 50);
  CHECK(res[0].pose.AngleTo(res[1].pose) < 1e-5);
  CHECK(res[0].pose.DistanceTo(res[1].pose) < 1e-6);
  CHECK(std::abs(res[0].inliers - res[1].inliers) <= 2);
  CHECK(st[0].kept == st[1].kept);
  CHECK(st[0].rejected_distance == st[1].rejected_distance);
  CHECK(st[0].no_depth == st[1].no_depth);
  for (std::size_t i = 0; i < mm[0].size(); ++i) {
    REQUIRE(mm[0][i].weight == mm[1][i].weight);
    if (mm[0][i].weight > 0) {
      REQUIRE(std::abs(mm[0][i].target.z - mm[1][i].target.z) < 1e-6f);
      REQUIRE(std::abs(mm[0][i].normal.x - mm[1][i].normal.x) < 1e-5f);
    }
  }
}

TEST_CASE("Gauss-Newton / PCG solver: cuda matches the cpu oracle", "[cuda][nonrigid]") {
  Scene sc;
  test::SmoothDeformation def;
  def.amp = 0.002;
  std::vector<DenseMatch> m;
  for (std::size_t i = 0; i < sc.p.size(); ++i) {
    const Eigen::Vector3d x = sc.p[i].cast<double>();
    DenseMatch d;
    d.target = ToFloat3(def(x).cast<float>());
    d.normal = ToFloat3(def.normal(x, sc.n[i].cast<double>()).cast<float>());
    d.weight = 1.f;
    m.push_back(d);
  }
  std::vector<SparseAnchor> anchors;
  for (std::size_t i = 0; i < sc.p.size(); i += 97) {
    SparseAnchor a;
    a.canonical = sc.p[i];
    a.target = def(sc.p[i].cast<double>()).cast<float>();
    anchors.push_back(a);
  }
  NonRigidReport rep[2];
  std::vector<Float3> pos[2];
  double err[2];
  for (int b = 0; b < 2; ++b) {
    const Context ctx = b == 0 ? test::CpuContext() : test::CudaContext();
    auto f = GridDeformationField::Create(ctx, Box()).value();
    REQUIRE(f.InsertNodes(sc.p).ok());
    auto X = Buffer<Float3>::FromHost(ctx, test::AsF3(sc.p)).value();
    auto M = Buffer<DenseMatch>::FromHost(ctx, m).value();
    NonRigidSolverOptions o;
    o.method = NonRigidMethod::kGaussNewtonPcg;
    o.point_to_point = 1.0;
    NonRigidProblem p;
    p.canonical_points = &X;
    p.dense = &M;
    p.anchors = anchors;
    auto r = NonRigidSolver::Create(o).value().Solve(f, p);
    REQUIRE(r.ok());
    rep[b] = *r;
    pos[b] = f.positions();
    auto w = f.ApplyHost(sc.p).value();
    double s = 0;
    for (std::size_t i = 0; i < sc.p.size(); ++i) s += (w[i].cast<double>() - def(sc.p[i].cast<double>())).norm();
    err[b] = s / sc.p.size();
    if (b == 1) {
      NonRigidSolverOptions oc;
      oc.method = NonRigidMethod::kCeres;
      CHECK(NonRigidSolver::Create(oc).value().Solve(f, p).status().code() == StatusCode::kUnavailable);
    }
  }
  INFO("cpu cost " << rep[0].final_cost << " err " << err[0] * 1e3 << " mm; cuda cost " << rep[1].final_cost << " err "
                   << err[1] * 1e3 << " mm");
  CHECK(rep[1].backend == BackendKind::kCuda);
  CHECK(rep[0].initial_cost == Catch::Detail::Approx(rep[1].initial_cost).epsilon(1e-5));
  CHECK(rep[0].final_cost == Catch::Detail::Approx(rep[1].final_cost).epsilon(2e-2));
  CHECK(rep[1].final_cost <= rep[1].initial_cost);
  CHECK(rep[0].dense_terms == rep[1].dense_terms);
  CHECK(rep[0].sparse_terms == rep[1].sparse_terms);
  CHECK(err[1] < 0.3e-3);
  double worst = 0;
  for (std::size_t i = 0; i < pos[0].size(); ++i) worst = std::max(worst, static_cast<double>((ToEigen(pos[0][i]) - ToEigen(pos[1][i])).norm()));
  CHECK(worst < 1e-4);
}
