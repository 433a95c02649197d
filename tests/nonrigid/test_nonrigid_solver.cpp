// Non-rigid solver: a known smooth deformation recovered from dense correspondences (Ceres and the
// Gauss-Newton/PCG oracle), ARAP keeps a rigid field rigid, the cost never rises, typed errors.
#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "nonrigid/nonrigid_synth.hpp"
#include "nrslam/volumetric/dense_association.hpp"
#include "nrslam/volumetric/nonrigid_solver.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

constexpr double kSpacing = 0.006;

GridDeformationFieldOptions Box() {
  GridDeformationFieldOptions o;
  o.spacing = kSpacing;
  o.bounds_min = {-0.06, -0.06, 0.44};
  o.bounds_max = {0.06, 0.06, 0.56};
  return o;
}

// A sheet z = 0.503 + bumps (canonical = camera frame), samples with normals, and their exact
// correspondences under a smooth deformation.
struct SheetProblem {
  std::vector<Eigen::Vector3f> x, n;
  std::vector<DenseMatch> m;
  test::SmoothDeformation def;
  SheetProblem(int grid, double half, double amp) {
    def.amp = amp;
    test::BumpySurface s;
    s.z0 = 0.503;
    s.a = 0.004;
    s.curv = 0;
    s.Sample(grid, half, &x, &n);
    for (std::size_t i = 0; i < x.size(); ++i) {
      const Eigen::Vector3d xi = x[i].cast<double>();
      DenseMatch d;
      d.target = ToFloat3(def(xi).cast<float>());
      d.normal = ToFloat3(def.normal(xi, n[i].cast<double>()).cast<float>());
      d.weight = 1.f;
      m.push_back(d);
    }
  }
  double MeanError(const GridDeformationField& f) const {
    auto w = f.ApplyHost(x).value();
    double s = 0;
    for (std::size_t i = 0; i < x.size(); ++i) s += (w[i].cast<double>() - def(x[i].cast<double>())).norm();
    return s / static_cast<double>(x.size());
  }
};

}  // namespace

TEST_CASE("non-rigid solver recovers a smooth deformation from dense correspondences", "[nonrigid][solver]") {
  const Context ctx = test::CpuContext();
  SheetProblem sp(110, 0.04, 0.002);
  for (NonRigidMethod method : {NonRigidMethod::kCeres, NonRigidMethod::kGaussNewtonPcg}) {
    auto f = GridDeformationField::Create(ctx, Box()).value();
    REQUIRE(f.InsertNodes(sp.x).ok());
    auto X = Buffer<Float3>::FromHost(ctx, test::AsF3(sp.x)).value();
    auto M = Buffer<DenseMatch>::FromHost(ctx, sp.m).value();
    NonRigidSolverOptions o;
    o.method = method;
    o.point_to_point = 1.0;  // exact correspondences: pin the tangential motion too
    if (method == NonRigidMethod::kGaussNewtonPcg) o.gn_iterations = {3, 3, 6};
    auto solver = NonRigidSolver::Create(o).value();
    NonRigidProblem p;
    p.canonical_points = &X;
    p.dense = &M;
    const double before = sp.MeanError(f);
    auto r = solver.Solve(f, p);
    REQUIRE(r.ok());
    const double after = sp.MeanError(f);
    INFO(ToString(method) << ": mean error " << before * 1e3 << " mm -> " << after * 1e3 << " mm, cost "
                          << r->initial_cost << " -> " << r->final_cost << ", iterations " << r->iterations);
    CHECK(before > 1e-3);
    CHECK(after < 0.05 * kSpacing);  // 0.3 mm for 6 mm cells
    CHECK(r->final_cost < 0.1 * r->initial_cost);
    CHECK(r->dense_terms == sp.x.size());
    CHECK(r->skipped == 0);
    if (method == NonRigidMethod::kGaussNewtonPcg) {
      CHECK(r->nodes_per_level.size() == 3);
      CHECK(r->nodes_per_level[0] < r->nodes_per_level[2]);
    }
  }
}

TEST_CASE("ARAP alone keeps a rigid field rigid", "[nonrigid][solver]") {
  const Context ctx = test::CpuContext();
  SheetProblem sp(40, 0.03, 0.0);
  for (NonRigidMethod method : {NonRigidMethod::kCeres, NonRigidMethod::kGaussNewtonPcg}) {
    auto f = GridDeformationField::Create(ctx, Box()).value();
    REQUIRE(f.InsertNodes(sp.x).ok());
    const Eigen::Quaternionf Q(Eigen::AngleAxisf(0.5f, Eigen::Vector3f(1, -2, 1).normalized()));
    const Eigen::Vector3f c(0.01f, 0.f, -0.004f);
    std::vector<Float3> pos;
    std::vector<Quat4> rot;
    for (const Float3& g : f.rest_positions()) {
      pos.push_back(ToFloat3(Q * ToEigen(g) + c));
      rot.push_back({Q.w(), Q.x(), Q.y(), Q.z()});
    }
    REQUIRE(f.SetNodeState(pos, rot).ok());
    NonRigidSolverOptions o;
    o.method = method;
    o.w_con = 0;
    auto r = NonRigidSolver::Create(o).value().Solve(f, NonRigidProblem{});
    REQUIRE(r.ok());
    CHECK(r->initial_cost < 1e-10);
    CHECK(r->final_cost <= r->initial_cost);
    double worst = 0;
    for (int i = 0; i < f.num_nodes(); ++i)
      worst = std::max(worst, static_cast<double>((ToEigen(f.positions()[i]) - ToEigen(pos[i])).norm()));
    CHECK(worst < 1e-6);
  }
}

TEST_CASE("ARAP with sparse anchors of a rigid motion makes the field rigid", "[nonrigid][solver]") {
  // Anchors move every sample by one rigid motion; ARAP spreads it: the whole field follows.
  const Context ctx = test::CpuContext();
  SheetProblem sp(30, 0.03, 0.0);
  auto f = GridDeformationField::Create(ctx, Box()).value();
  REQUIRE(f.InsertNodes(sp.x).ok());
  const Eigen::Quaternionf Q(Eigen::AngleAxisf(0.05f, Eigen::Vector3f::UnitZ()));
  const Eigen::Vector3f c(0.002f, -0.001f, 0.001f);
  const Eigen::Vector3f centre(0, 0, 0.503f);
  std::vector<SparseAnchor> anchors;
  for (std::size_t i = 0; i < sp.x.size(); i += 7) {
    SparseAnchor a;
    a.canonical = sp.x[i];
    a.target = Q * (sp.x[i] - centre) + centre + c;
    anchors.push_back(a);
  }
  NonRigidSolverOptions o;
  o.w_con = 0;
  o.method = NonRigidMethod::kCeres;
  o.gn_iterations = {5, 5, 5};
  NonRigidProblem p;
  p.anchors = anchors;
  p.sparse_weight = 100;
  auto r = NonRigidSolver::Create(o).value().Solve(f, p);
  REQUIRE(r.ok());
  CHECK(r->sparse_terms == anchors.size());
  auto w = f.ApplyHost(sp.x).value();
  double worst = 0;
  for (std::size_t i = 0; i < sp.x.size(); ++i)
    worst = std::max(worst, static_cast<double>((w[i] - (Q * (sp.x[i] - centre) + centre + c)).norm()));
  CHECK(worst < 1e-4);
}

TEST_CASE("non-rigid solver never raises the cost it started from", "[nonrigid][solver]") {
  const Context ctx = test::CpuContext();
  SheetProblem sp(60, 0.035, 0.003);
  // Corrupt a third of the correspondences with large outliers.
  std::mt19937 rng(11);
  std::normal_distribution<float> nd(0.f, 0.01f);
  for (std::size_t i = 0; i < sp.m.size(); i += 3) {
    sp.m[i].target.x += nd(rng);
    sp.m[i].target.z += nd(rng);
  }
  for (NonRigidMethod method : {NonRigidMethod::kCeres, NonRigidMethod::kGaussNewtonPcg}) {
    for (double damping : {1e-6, 1e-3, 10.0}) {
      auto f = GridDeformationField::Create(ctx, Box()).value();
      REQUIRE(f.InsertNodes(sp.x).ok());
      auto X = Buffer<Float3>::FromHost(ctx, test::AsF3(sp.x)).value();
      auto M = Buffer<DenseMatch>::FromHost(ctx, sp.m).value();
      NonRigidSolverOptions o;
      o.method = method;
      o.initial_damping = damping;
      o.pcg_iterations = 2;  // poor steps on purpose
      NonRigidProblem p;
      p.canonical_points = &X;
      p.dense = &M;
      auto solver = NonRigidSolver::Create(o).value();
      auto e = solver.Evaluate(f, p);  // E_con is anchored at the state it is evaluated in
      REQUIRE(e.ok());
      auto r = solver.Solve(f, p);
      REQUIRE(r.ok());
      CHECK(r->final_cost <= r->initial_cost);
      CHECK(r->final_cost < r->initial_cost);
      CHECK(e->final_cost == Catch::Detail::Approx(r->initial_cost).epsilon(1e-9));
    }
  }
}

TEST_CASE("non-rigid solver rejects bad input with typed errors", "[nonrigid][solver]") {
  const Context ctx = test::CpuContext();
  NonRigidSolverOptions o;
  o.w_reg = -1;
  CHECK(o.Validate().message().find("w_reg") != std::string::npos);
  o = {};
  o.gn_iterations = {1};
  CHECK(o.Validate().code() == StatusCode::kInvalidArgument);
  o = {};
  o.levels = 7;
  CHECK(o.Validate().code() == StatusCode::kInvalidArgument);
  CHECK(o.SparseWeight(0) == 10.0);
  CHECK(o.SparseWeight(50) == Catch::Detail::Approx(55.0));
  CHECK(o.SparseWeight(1000) == 100.0);

  auto solver = NonRigidSolver::Create().value();
  auto f = GridDeformationField::Create(ctx, Box()).value();
  CHECK(solver.Solve(f, {}).status().code() == StatusCode::kFailedPrecondition);  // no nodes
  SheetProblem sp(10, 0.02, 0.001);
  REQUIRE(f.InsertNodes(sp.x).ok());
  auto X = Buffer<Float3>::FromHost(ctx, test::AsF3(sp.x)).value();
  auto M = Buffer<DenseMatch>::FromHost(ctx, std::vector<DenseMatch>(3)).value();
  NonRigidProblem p;
  p.canonical_points = &X;
  CHECK(solver.Solve(f, p).status().code() == StatusCode::kInvalidArgument);  // dense missing
  p.dense = &M;
  CHECK(solver.Solve(f, p).status().code() == StatusCode::kInvalidArgument);  // size mismatch
  std::vector<SparseAnchor> bad(1);
  bad[0].canonical = {NAN, 0, 0};
  NonRigidProblem q;
  q.anchors = bad;
  auto e = solver.Solve(f, q);
  CHECK(e.status().code() == StatusCode::kInvalidArgument);
  CHECK(e.status().message().find("anchor 0") != std::string::npos);
}

TEST_CASE("association + solver track a rendered deformation of a surface", "[nonrigid][solver]") {
  // Canonical: the bumpy surface; observed: the same surface pushed along z by 3 mm bumps, rendered
  // into a 320x240 depth map. Two rounds of warp -> associate -> solve (projective ICP style).
  const Context ctx = test::CpuContext();
  const CameraIntrinsics K = test::SmallCamera(320, 240);
  test::BumpySurface canon;
  canon.a = 0.004;
  canon.curv = 0.5;
  struct Pushed {
    test::BumpySurface s;
    double h(double x, double y) const { return s.h(x, y) + 0.003 * std::sin(x / 0.03) * std::cos(y / 0.04); }
  } pushed{canon};
  std::vector<float> depth(static_cast<std::size_t>(K.width) * K.height, 0.f);
  for (int v = 0; v < K.height; ++v)
    for (int u = 0; u < K.width; ++u) {
      const double dx = (u - K.cx) / K.fx, dy = (v - K.cy) / K.fy;
      double z = canon.z0;
      for (int it = 0; it < 40; ++it) z = pushed.h(z * dx, z * dy);
      depth[static_cast<std::size_t>(v) * K.width + u] = static_cast<float>(z);
    }
  std::vector<Eigen::Vector3f> x, n;
  canon.Sample(100, 0.05, &x, &n);
  auto f = GridDeformationField::Create(ctx, Box()).value();
  REQUIRE(f.InsertNodes(x).ok());
  auto X = Buffer<Float3>::FromHost(ctx, test::AsF3(x)).value();
  auto N = Buffer<Float3>::FromHost(ctx, test::AsF3(n)).value();
  auto D = Buffer<float>::FromHost(ctx, depth).value();
  auto assoc = DenseAssociation::Create(ctx).value();
  NonRigidSolverOptions o;
  o.method = NonRigidMethod::kGaussNewtonPcg;
  auto solver = NonRigidSolver::Create(o).value();
  auto z_error = [&] {
    auto w = f.ApplyHost(x).value();
    double s = 0;
    for (const auto& p : w) s += std::abs(p.z() - pushed.h(p.x(), p.y()));
    return s / static_cast<double>(w.size());
  };
  const double before = z_error();
  Buffer<Float3> W, WN;
  Buffer<DenseMatch> M;
  for (int round = 0; round < 2; ++round) {
    REQUIRE(f.Apply(X, W, &N, &WN).ok());
    auto st = assoc.Associate(W, WN, D, K, SE3(), M);
    REQUIRE(st.ok());
    CHECK(st->kept > x.size() / 2);
    NonRigidProblem p;
    p.canonical_points = &X;
    p.dense = &M;
    auto r = solver.Solve(f, p);
    REQUIRE(r.ok());
    CHECK(r->final_cost <= r->initial_cost);
  }
  const double after = z_error();
  INFO("mean surface distance along z " << before * 1e3 << " mm -> " << after * 1e3 << " mm");
  CHECK(before > 1e-3);
  CHECK(after < 0.1e-3);  // measured 0.02 mm
}
