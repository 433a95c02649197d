// Suite "nonrigid": the volumetric tracker's per-frame steps at 640x480 scale — projective ICP of a
// ~270k-point model against a rendered 640x480 depth map, dense association of the same samples,
// and one non-rigid solve (6 mm grid, ~20k nodes, every sample a dense term) by Gauss-Newton/PCG
// (3 levels x 3 iterations x 10 PCG) and, on the CPU, by Ceres (9 LM iterations).
#include <cmath>

#include "bench.hpp"

namespace nrslam::bench {
namespace {

struct Surface {
  double z0 = 0.5, a = 0.012, lx = 0.025, ly = 0.02, curv = 1.0;
  double h(double x, double y) const { return z0 + a * std::sin(x / lx) * std::cos(y / ly) + 0.5 * curv * (x * x + y * y); }
  Eigen::Vector3d normal(double x, double y) const {
    const double hx = a / lx * std::cos(x / lx) * std::cos(y / ly) + curv * x;
    const double hy = -a / ly * std::sin(x / lx) * std::sin(y / ly) + curv * y;
    return Eigen::Vector3d(hx, hy, -1.0).normalized();
  }
};

Eigen::Vector3d Deform(const Eigen::Vector3d& x) {
  const double amp = 0.002, l = 0.04;
  return x + amp * Eigen::Vector3d(0.8 * std::sin(x.x() / l), std::cos(x.y() / l) - 1.0 + 0.3 * std::sin(x.x() / l),
                                   std::sin(x.x() / l) * std::cos(x.y() / l));
}

void Run(const SuiteEnv& env, Reporter& rep) {
  CameraIntrinsics K;
  K.width = 640;
  K.height = 480;
  K.fx = K.fy = 525;
  K.cx = 319.5;
  K.cy = 239.5;
  Surface s;
  std::vector<float> depth(640 * 480, 0.f);
  for (int v = 0; v < K.height; ++v)
    for (int u = 0; u < K.width; ++u) {
      const double dx = (u - K.cx) / K.fx, dy = (v - K.cy) / K.fy;
      double z = s.z0;
      for (int it = 0; it < 40; ++it) z = s.h(z * dx, z * dy);
      depth[static_cast<std::size_t>(v) * 640 + u] = static_cast<float>(z);
    }
  const int grid = env.quick ? 260 : 520;
  const double half = 0.2;
  std::vector<Eigen::Vector3f> pc, nc;
  for (int j = 0; j < grid; ++j)
    for (int i = 0; i < grid; ++i) {
      const double x = -half + 2 * half * (i + 0.5) / grid, y = -half + 2 * half * (j + 0.5) / grid;
      pc.emplace_back(static_cast<float>(x), static_cast<float>(y), static_cast<float>(s.h(x, y)));
      nc.push_back(s.normal(x, y).cast<float>());
    }
  const SE3 T(Eigen::Quaterniond(Eigen::AngleAxisd(0.03, Eigen::Vector3d(0.3, -1, 0.4).normalized())),
              Eigen::Vector3d(0.005, -0.003, 0.008));
  const SE3 Ti = T.inverse();
  std::vector<Eigen::Vector3f> pm(pc.size()), nm(pc.size());
  for (std::size_t i = 0; i < pc.size(); ++i) {
    pm[i] = (Ti * pc[i].cast<double>()).cast<float>();
    nm[i] = (Ti.rotation() * nc[i].cast<double>()).cast<float>();
  }
  // Exact correspondences of the samples under a smooth deformation (target normals numerically).
  std::vector<DenseMatch> matches(pc.size());
  for (std::size_t i = 0; i < pc.size(); ++i) {
    const Eigen::Vector3d x = pc[i].cast<double>();
    Eigen::Matrix3d J;
    for (int k = 0; k < 3; ++k) {
      Eigen::Vector3d d = Eigen::Vector3d::Zero();
      d[k] = 1e-6;
      J.col(k) = (Deform(x + d) - Deform(x - d)) / 2e-6;
    }
    matches[i].target = ToFloat3(Deform(x).cast<float>());
    matches[i].normal = ToFloat3((J.inverse().transpose() * nc[i].cast<double>()).normalized().cast<float>());
    matches[i].weight = 1.f;
  }
  const int repeats = env.quick ? 3 : 9;
  auto as_f3 = [](const std::vector<Eigen::Vector3f>& v) {
    return std::span<const Float3>(reinterpret_cast<const Float3*>(v.data()), v.size());
  };
  for (const Context& ctx : env.contexts) {
    const std::string backend(ToString(ctx.backend()));
    auto P = Check(Buffer<Float3>::FromHost(ctx, as_f3(pm)), "upload");
    auto N = Check(Buffer<Float3>::FromHost(ctx, as_f3(nm)), "upload");
    auto D = Check(Buffer<float>::FromHost(ctx, depth), "upload");
    // ICP.
    auto icp = Check(ProjectiveIcp::Create(ctx), "icp");
    IcpResult res;
    auto t_icp = TimeRepeated(ctx, 1, repeats, [&] { res = Check(icp.Align(P, N, D, K), "align"); });
    Record ri;
    ri.suite = "nonrigid";
    ri.case_name = "icp_640x480_" + std::to_string(pm.size() / 1000) + "k";
    ri.backend = backend;
    ri.device = ctx.device_name();
    ri.items = static_cast<double>(pm.size());
    ri.samples_ms = t_icp;
    ri.Metric("iterations", static_cast<double>(res.iterations));
    ri.Metric("inliers", static_cast<double>(res.inliers));
    ri.Metric("rms_mm", res.rms * 1e3);
    ri.Metric("rotation_error_deg", res.pose.AngleTo(T) * 180 / M_PI);
    ri.Metric("translation_error_mm", res.pose.DistanceTo(T) * 1e3);
    ri.Metric("converged", res.converged);
    rep.Add(std::move(ri));
    // Association.
    auto da = Check(DenseAssociation::Create(ctx), "assoc");
    Buffer<DenseMatch> out;
    DenseAssociationStats st;
    auto t_as = TimeRepeated(ctx, 1, repeats, [&] { st = Check(da.Associate(P, N, D, K, T, out), "associate"); });
    Record ra;
    ra.suite = "nonrigid";
    ra.case_name = "associate_640x480_" + std::to_string(pm.size() / 1000) + "k";
    ra.backend = backend;
    ra.device = ctx.device_name();
    ra.items = static_cast<double>(pm.size());
    ra.samples_ms = t_as;
    ra.Metric("kept", static_cast<double>(st.kept));
    rep.Add(std::move(ra));
    // Solve.
    GridDeformationFieldOptions fo;
    fo.spacing = 0.006;
    fo.bounds_min = {-0.3, -0.3, 0.4};
    fo.bounds_max = {0.3, 0.3, 0.65};
    auto field = Check(GridDeformationField::Create(ctx, fo), "field");
    Check(field.InsertNodes(pc).status(), "insert");
    auto X = Check(Buffer<Float3>::FromHost(ctx, as_f3(pc)), "upload");
    auto M = Check(Buffer<DenseMatch>::FromHost(ctx, matches), "upload");
    NonRigidProblem prob;
    prob.canonical_points = &X;
    prob.dense = &M;
    std::vector<NonRigidMethod> methods = {NonRigidMethod::kGaussNewtonPcg};
    if (!ctx.is_cuda()) methods.push_back(NonRigidMethod::kCeres);
    for (NonRigidMethod method : methods) {
      NonRigidSolverOptions so;
      so.method = method;
      auto solver = Check(NonRigidSolver::Create(so), "solver");
      NonRigidReport r;
      const int solve_repeats = env.quick ? 1 : (method == NonRigidMethod::kCeres ? 2 : 5);
      auto t_solve = TimeRepeated(ctx, method == NonRigidMethod::kCeres ? 0 : 1, solve_repeats, [&] {
        Check(field.ResetToRest(), "reset");
        r = Check(solver.Solve(field, prob), "solve");
      });
      auto w = Check(field.ApplyHost(pc), "apply");
      double err = 0, err0 = 0, nerr = 0;
      for (std::size_t i = 0; i < pc.size(); ++i) {
        const Eigen::Vector3d q = Deform(pc[i].cast<double>());
        err += (w[i].cast<double>() - q).norm();
        err0 += (pc[i].cast<double>() - q).norm();
        nerr += std::abs(ToEigen(matches[i].normal).cast<double>().dot(w[i].cast<double>() - q));
      }
      Record rs;
      rs.suite = "nonrigid";
      rs.case_name = std::string("solve_") + std::string(ToString(method)) + "_" + std::to_string(field.num_nodes() / 1000) + "k_nodes";
      rs.backend = backend;
      rs.device = ctx.device_name();
      rs.items = static_cast<double>(r.dense_terms);
      rs.samples_ms = t_solve;
      rs.Metric("nodes", static_cast<double>(field.num_nodes()));
      rs.Metric("unknowns", 6.0 * field.num_nodes());
      rs.Metric("dense_terms", static_cast<double>(r.dense_terms));
      rs.Metric("arap_edges", static_cast<double>(r.arap_edges));
      rs.Metric("iterations", static_cast<double>(r.iterations));
      rs.Metric("pcg_iterations", static_cast<double>(r.pcg_iterations));
      rs.Metric("cost_ratio", r.final_cost / r.initial_cost);
      rs.Metric("mean_error_before_mm", err0 / pc.size() * 1e3);
      rs.Metric("mean_error_after_mm", err / pc.size() * 1e3);
      rs.Metric("mean_normal_error_after_mm", nerr / pc.size() * 1e3);  // along the target normal
      if (method == NonRigidMethod::kCeres) {
        rs.Metric("ceres_preprocess_s", r.ceres_preprocess_s);
        rs.Metric("ceres_evaluate_s", r.ceres_evaluate_s);
        rs.Metric("ceres_linear_s", r.ceres_linear_s);
      }
      rep.Add(std::move(rs));
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("nonrigid",
                   "volumetric tracker at 640x480: projective ICP, dense association, one non-rigid solve (GN/PCG, Ceres)",
                   Run);

}  // namespace nrslam::bench
