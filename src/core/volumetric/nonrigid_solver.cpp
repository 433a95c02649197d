#include "nrslam/volumetric/nonrigid_solver.hpp"

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <algorithm>
#include <cmath>
#include <unordered_map>

#include "backends/nonrigid_ops.hpp"
#include "context_impl.hpp"
#include "validate.hpp"
#include "volumetric/grid_field_impl.hpp"

namespace nrslam {

std::string_view ToString(NonRigidMethod m) {
  switch (m) {
    case NonRigidMethod::kAuto: return "auto";
    case NonRigidMethod::kGaussNewtonPcg: return "gauss_newton_pcg";
    case NonRigidMethod::kCeres: return "ceres";
  }
  return "unknown";
}

Status NonRigidSolverOptions::Validate() const {
  constexpr const char* kOwner = "NonRigidSolverOptions";
  NRSLAM_OPTION_FINITE(kOwner, w_reg);
  NRSLAM_OPTION_GE(kOwner, w_reg, 0);
  NRSLAM_OPTION_FINITE(kOwner, w_dense);
  NRSLAM_OPTION_GE(kOwner, w_dense, 0);
  NRSLAM_OPTION_FINITE(kOwner, w_con);
  NRSLAM_OPTION_GE(kOwner, w_con, 0);
  NRSLAM_OPTION_FINITE(kOwner, point_to_point);
  NRSLAM_OPTION_GE(kOwner, point_to_point, 0);
  NRSLAM_OPTION_FINITE(kOwner, sparse_weight_start);
  NRSLAM_OPTION_GE(kOwner, sparse_weight_start, 0);
  NRSLAM_OPTION_FINITE(kOwner, sparse_weight_end);
  NRSLAM_OPTION_GE(kOwner, sparse_weight_end, 0);
  NRSLAM_OPTION_GE(kOwner, sparse_ramp_frames, 1);
  NRSLAM_OPTION_GE(kOwner, levels, 1);
  NRSLAM_OPTION_LE(kOwner, levels, 4);
  if (!gn_iterations.empty() && static_cast<int>(gn_iterations.size()) != levels)
    return InvalidArgument("NonRigidSolverOptions.gn_iterations has " + std::to_string(gn_iterations.size()) +
                           " entries: must be empty or one per level (" + std::to_string(levels) + ")");
  for (std::size_t i = 0; i < gn_iterations.size(); ++i)
    if (gn_iterations[i] < 1)
      return InvalidArgument("NonRigidSolverOptions.gn_iterations[" + std::to_string(i) + "] = " +
                             std::to_string(gn_iterations[i]) + ": must be >= 1");
  NRSLAM_OPTION_GE(kOwner, pcg_iterations, 1);
  NRSLAM_OPTION_FINITE(kOwner, initial_damping);
  NRSLAM_OPTION_GT(kOwner, initial_damping, 0);
  NRSLAM_OPTION_GE(kOwner, ceres_threads, 0);
  NRSLAM_OPTION_GE(kOwner, ceres_cg_iterations, 1);
  return Status::Ok();
}

double NonRigidSolverOptions::SparseWeight(int frame) const {
  const double a = std::clamp(static_cast<double>(frame) / sparse_ramp_frames, 0.0, 1.0);
  return sparse_weight_start + a * (sparse_weight_end - sparse_weight_start);
}

std::vector<int> NonRigidSolverOptions::iterations_per_level() const {
  if (!gn_iterations.empty()) return gn_iterations;
  return std::vector<int>(static_cast<std::size_t>(levels), 3);
}

Expected<NonRigidSolver> NonRigidSolver::Create(const NonRigidSolverOptions& options) {
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  NonRigidSolver s;
  s.options_ = options;
  return s;
}

namespace {

using kernels::ArapEdgeT;
using kernels::DataTerm;

template <typename T>
bool OnBackend(const Buffer<T>& b, const Context& ctx) {
  return b.has_context() && b.memory() == (ctx.is_cuda() ? MemoryKind::kCuda : MemoryKind::kHost);
}

template <typename T>
Expected<Buffer<T>> MakeBuffer(const Context& ctx, std::size_t n) {
  return Buffer<T>::Create(ctx, n);
}

#define NR_ASSIGN(lhs, expr)              \
  do {                                    \
    auto nr_tmp_ = (expr);                \
    if (!nr_tmp_.ok()) return nr_tmp_.status(); \
    lhs = std::move(nr_tmp_).value();     \
  } while (0)

#define NR_OP(ctx, fn, ...) NRSLAM_RETURN_IF_ERROR(NRSLAM_NONRIGID_DISPATCH(ctx, fn, __VA_ARGS__))

// The energy of one solve in the memory of the field's backend.
struct Prepared {
  Context ctx;
  int num_nodes = 0;
  Buffer<DataTerm> terms;
  std::int64_t num_dense = 0, num_terms = 0;
  std::size_t skipped = 0, sparse_terms = 0;
  Buffer<ArapEdgeT> edges;
  Buffer<Float3> rest, pos, anchor, trial_pos;
  Buffer<Quat4> rot, trial_rot;
  float w_reg = 0, w_con = 0;
  float R[9], t[3];

  kernels::EnergyView View(bool trial) const {
    kernels::EnergyView v;
    v.num_nodes = num_nodes;
    v.rest = rest.data();
    v.pos = trial ? trial_pos.data() : pos.data();
    v.rot = trial ? trial_rot.data() : rot.data();
    v.anchor = anchor.data();
    v.num_terms = num_terms;
    v.terms = terms.data();
    v.num_edges = static_cast<std::int64_t>(edges.size());
    v.edges = edges.data();
    v.w_reg = w_reg;
    v.w_con = w_con;
    std::copy(R, R + 9, v.R);
    std::copy(t, t + 3, v.t);
    return v;
  }
};

// Directed 6-neighbour lattice edges between active nodes.
std::vector<ArapEdgeT> LatticeEdges(const GridDeformationField::Impl& m) {
  std::vector<ArapEdgeT> e;
  e.reserve(m.coords.size() * 6);
  const int off[6][3] = {{1, 0, 0}, {-1, 0, 0}, {0, 1, 0}, {0, -1, 0}, {0, 0, 1}, {0, 0, -1}};
  for (std::size_t i = 0; i < m.coords.size(); ++i) {
    const Eigen::Vector3i c = m.coords[i];
    for (const auto& o : off) {
      const int x = c.x() + o[0], y = c.y() + o[1], z = c.z() + o[2];
      if (x < 0 || y < 0 || z < 0 || x >= m.nx || y >= m.ny || z >= m.nz) continue;
      const std::int32_t j = m.index[static_cast<std::size_t>(m.Linear(x, y, z))];
      if (j >= 0) e.push_back({static_cast<std::int32_t>(i), j});
    }
  }
  return e;
}

Expected<Prepared> Prepare(const NonRigidSolverOptions& o, const GridDeformationField& field, const NonRigidProblem& p) {
  const char* kWhere = "NonRigidSolver: ";
  if (field.num_nodes() == 0) return FailedPrecondition(std::string(kWhere) + "the field has no active node");
  const auto& m = field.impl();
  const Context& ctx = m.ctx;
  if (m.rest.empty()) return FailedPrecondition(std::string(kWhere) + "the field has no active node");
  if ((p.canonical_points == nullptr) != (p.dense == nullptr))
    return InvalidArgument(std::string(kWhere) + "canonical_points and dense must both be given or both be null");
  if (p.dense) {
    if (!OnBackend(*p.canonical_points, ctx) || !OnBackend(*p.dense, ctx))
      return InvalidArgument(std::string(kWhere) + "canonical_points and dense must be in the field's backend memory");
    if (p.canonical_points->size() != p.dense->size())
      return InvalidArgument(std::string(kWhere) + std::to_string(p.dense->size()) + " dense matches for " +
                             std::to_string(p.canonical_points->size()) + " samples");
  }
  for (std::size_t i = 0; i < p.anchors.size(); ++i)
    if (!p.anchors[i].canonical.allFinite() || !p.anchors[i].target.allFinite())
      return InvalidArgument(std::string(kWhere) + "anchor " + std::to_string(i) + " is not finite");
  const double ws = p.sparse_weight < 0 ? o.SparseWeight(p.frame) : p.sparse_weight;
  if (!std::isfinite(ws)) return InvalidArgument(std::string(kWhere) + "sparse_weight is not finite");

  Prepared pr;
  pr.ctx = ctx;
  pr.num_nodes = static_cast<int>(m.rest.size());
  pr.w_reg = static_cast<float>(o.w_reg);
  pr.w_con = static_cast<float>(o.w_con);
  const kernels::GridView gv = m.View();
  std::copy(gv.R, gv.R + 9, pr.R);
  std::copy(gv.t, gv.t + 3, pr.t);

  const std::size_t n_dense_in = p.dense ? p.dense->size() : 0;
  NR_ASSIGN(pr.terms, MakeBuffer<DataTerm>(ctx, n_dense_in + p.anchors.size()));
  if (n_dense_in > 0) {
    std::int64_t count = 0, incomplete = 0;
    NR_OP(ctx, BuildDenseTerms, gv, p.canonical_points->data(), p.dense->data(), static_cast<std::int64_t>(n_dense_in),
          static_cast<float>(o.w_dense), static_cast<float>(o.w_dense * o.point_to_point), pr.terms.data(), &count,
          &incomplete);
    pr.num_dense = count;
    pr.skipped += static_cast<std::size_t>(incomplete);
  }
  // Sparse anchors (host), appended after the dense terms.
  std::vector<DataTerm> sparse;
  const kernels::GridView hv = m.HostView();
  for (const SparseAnchor& a : p.anchors) {
    DataTerm d;
    const Float3 x{a.canonical.x(), a.canonical.y(), a.canonical.z()};
    if (kernels::CellCorners(hv, x, d.node, d.alpha) != 8) {
      ++pr.skipped;
      continue;
    }
    d.target = {a.target.x(), a.target.y(), a.target.z()};
    d.normal = {0, 0, 0};
    d.sp2 = 0;
    d.spp2 = static_cast<float>(ws);
    sparse.push_back(d);
  }
  if (!sparse.empty())
    NRSLAM_RETURN_IF_ERROR(detail::CopyToBackend(ctx, pr.terms.data() + pr.num_dense, sparse.data(),
                                                 sparse.size() * sizeof(DataTerm)));
  pr.sparse_terms = sparse.size();
  pr.num_terms = pr.num_dense + static_cast<std::int64_t>(sparse.size());
  NR_ASSIGN(pr.edges, Buffer<ArapEdgeT>::FromHost(ctx, LatticeEdges(m)));
  NR_ASSIGN(pr.rest, Buffer<Float3>::FromHost(ctx, m.rest));
  NR_ASSIGN(pr.pos, Buffer<Float3>::FromHost(ctx, m.pos));
  NR_ASSIGN(pr.anchor, Buffer<Float3>::FromHost(ctx, m.pos));
  NR_ASSIGN(pr.rot, Buffer<Quat4>::FromHost(ctx, m.rot));
  NR_ASSIGN(pr.trial_pos, MakeBuffer<Float3>(ctx, m.rest.size()));
  NR_ASSIGN(pr.trial_rot, MakeBuffer<Quat4>(ctx, m.rest.size()));
  return pr;
}

Status Cost(const Prepared& pr, bool trial, double out[4]) {
  return NRSLAM_NONRIGID_DISPATCH(pr.ctx, EnergyCost, pr.View(trial), pr.num_dense, out);
}
double Sum4(const double c[4]) { return c[0] + c[1] + c[2] + c[3]; }

// A hierarchy level: prolongation from a lattice of spacing s * 2^level.
struct Level {
  int num_coarse = 0;
  Buffer<kernels::ProlongEntry> P;
};

Expected<Level> MakeLevel(const Context& ctx, const GridDeformationField::Impl& m, int level) {
  Level L;
  const int f = 1 << level;
  std::unordered_map<std::int64_t, std::int32_t> ids;
  std::vector<kernels::ProlongEntry> P(m.coords.size());
  auto key = [](std::int64_t x, std::int64_t y, std::int64_t z) { return (x << 42) ^ (y << 21) ^ z; };
  for (std::size_t i = 0; i < m.coords.size(); ++i) {
    const Eigen::Vector3i c = m.coords[i];
    const int cx = c.x() / f, cy = c.y() / f, cz = c.z() / f;
    const float ax = static_cast<float>(c.x() - cx * f) / f, ay = static_cast<float>(c.y() - cy * f) / f,
                az = static_cast<float>(c.z() - cz * f) / f;
    for (int q = 0; q < 8; ++q) {
      const int dx = q & 1, dy = (q >> 1) & 1, dz = (q >> 2) & 1;
      const float w = (dx ? ax : 1.f - ax) * (dy ? ay : 1.f - ay) * (dz ? az : 1.f - az);
      if (w <= 0.f) {
        P[i].coarse[q] = -1;
        P[i].w[q] = 0.f;
        continue;
      }
      auto [it, fresh] = ids.try_emplace(key(cx + dx, cy + dy, cz + dz), static_cast<std::int32_t>(ids.size()));
      P[i].coarse[q] = it->second;
      P[i].w[q] = w;
    }
  }
  L.num_coarse = static_cast<int>(ids.size());
  NR_ASSIGN(L.P, Buffer<kernels::ProlongEntry>::FromHost(ctx, P));
  return L;
}

struct GnScratch {
  Buffer<float> g_f, d_f, g, d, x, r, z, p, q, pf, qf, delta_f;
};

// Gauss-Newton / PCG over the hierarchy. Updates pr.pos / pr.rot.
Status SolveGaussNewton(const NonRigidSolverOptions& o, const GridDeformationField::Impl& m, Prepared& pr,
                        NonRigidReport* rep) {
  const Context& ctx = pr.ctx;
  const std::int64_t nf = 6ll * pr.num_nodes;
  GnScratch s;
  for (Buffer<float>* b : {&s.g_f, &s.d_f, &s.pf, &s.qf, &s.delta_f}) NR_ASSIGN(*b, MakeBuffer<float>(ctx, static_cast<std::size_t>(nf)));
  const std::vector<int> iters = o.iterations_per_level();
  double c4[4];
  NRSLAM_RETURN_IF_ERROR(Cost(pr, false, c4));
  double cost = Sum4(c4);
  float lambda = static_cast<float>(o.initial_damping);
  const float eps = 1e-12f;
  for (int li = 0; li < o.levels; ++li) {
    const int level = o.levels - 1 - li;
    Level L;
    if (level > 0) NR_ASSIGN(L, MakeLevel(ctx, m, level));
    const std::int64_t nv = level > 0 ? 6ll * L.num_coarse : nf;
    rep->nodes_per_level.push_back(level > 0 ? L.num_coarse : pr.num_nodes);
    for (Buffer<float>* b : {&s.g, &s.d, &s.x, &s.r, &s.z, &s.p, &s.q}) NR_ASSIGN(*b, MakeBuffer<float>(ctx, static_cast<std::size_t>(nv)));
    // A p (+ damping), in level space.
    auto apply_A = [&](const float* p, float* q, const float* diag) -> Status {
      const kernels::EnergyView v = pr.View(false);
      if (level > 0) {
        NR_OP(ctx, Prolong, L.P.data(), pr.num_nodes, p, s.pf.data());
        NR_OP(ctx, ApplyJtJ, v, s.pf.data(), s.qf.data());
        NR_OP(ctx, Restrict, L.P.data(), pr.num_nodes, s.qf.data(), q, L.num_coarse, false);
      } else {
        NR_OP(ctx, ApplyJtJ, v, p, q);
      }
      NR_OP(ctx, AddDamping, nv, p, diag, lambda, eps, q);
      return Status::Ok();
    };
    for (int it = 0; it < iters[static_cast<std::size_t>(li)]; ++it) {
      ++rep->iterations;
      const kernels::EnergyView v = pr.View(false);
      NR_OP(ctx, GradDiag, v, s.g_f.data(), s.d_f.data());
      float* g = s.g_f.data();
      float* d = s.d_f.data();
      if (level > 0) {
        NR_OP(ctx, Restrict, L.P.data(), pr.num_nodes, s.g_f.data(), s.g.data(), L.num_coarse, false);
        NR_OP(ctx, Restrict, L.P.data(), pr.num_nodes, s.d_f.data(), s.d.data(), L.num_coarse, true);
        g = s.g.data();
        d = s.d.data();
      }
      // PCG on (A + lambda D + eps) x = -g.
      NR_OP(ctx, Fill, nv, 0.f, s.x.data());
      NR_OP(ctx, Fill, nv, 0.f, s.r.data());
      NR_OP(ctx, Axpy, nv, -1.f, g, s.r.data());
      NR_OP(ctx, Precondition, nv, s.r.data(), d, lambda, eps, s.z.data());
      NR_OP(ctx, Fill, nv, 0.f, s.p.data());
      NR_OP(ctx, Axpy, nv, 1.f, s.z.data(), s.p.data());
      double rz = 0;
      NR_OP(ctx, Dot, s.r.data(), s.z.data(), nv, &rz);
      const double rz0 = rz;
      for (int k = 0; k < o.pcg_iterations && rz > 1e-20 * rz0 && rz > 0; ++k) {
        NRSLAM_RETURN_IF_ERROR(apply_A(s.p.data(), s.q.data(), d));
        double pq = 0;
        NR_OP(ctx, Dot, s.p.data(), s.q.data(), nv, &pq);
        ++rep->pcg_iterations;
        if (!(pq > 0)) break;
        const float alpha = static_cast<float>(rz / pq);
        NR_OP(ctx, Axpy, nv, alpha, s.p.data(), s.x.data());
        NR_OP(ctx, Axpy, nv, -alpha, s.q.data(), s.r.data());
        NR_OP(ctx, Precondition, nv, s.r.data(), d, lambda, eps, s.z.data());
        double rz_new = 0;
        NR_OP(ctx, Dot, s.r.data(), s.z.data(), nv, &rz_new);
        const float beta = static_cast<float>(rz_new / rz);
        rz = rz_new;
        NR_OP(ctx, Xpby, nv, s.z.data(), beta, s.p.data());
      }
      const float* delta = s.x.data();
      if (level > 0) {
        NR_OP(ctx, Prolong, L.P.data(), pr.num_nodes, s.x.data(), s.delta_f.data());
        delta = s.delta_f.data();
      }
      NR_OP(ctx, UpdateNodes, pr.num_nodes, pr.pos.data(), pr.rot.data(), delta, pr.trial_pos.data(), pr.trial_rot.data());
      double t4[4];
      NRSLAM_RETURN_IF_ERROR(Cost(pr, true, t4));
      const double trial = Sum4(t4);
      if (std::isfinite(trial) && trial < cost) {
        std::swap(pr.pos, pr.trial_pos);
        std::swap(pr.rot, pr.trial_rot);
        cost = trial;
        ++rep->accepted;
        lambda = std::max(lambda / 3.f, 1e-6f);
      } else {
        lambda = std::min(lambda * 4.f, 1e6f);
      }
    }
  }
  return Status::Ok();
}

// ---- Ceres ---------------------------------------------------------------------------------------

class DataCost final : public ceres::SizedCostFunction<4, 3, 3, 3, 3, 3, 3, 3, 3> {
 public:
  DataCost(const DataTerm& d, const Eigen::Matrix3d& R, const Eigen::Vector3d& t) : d_(d), R_(R), t_(t) {}
  bool Evaluate(double const* const* params, double* res, double** jac) const override {
    Eigen::Vector3d s = Eigen::Vector3d::Zero();
    for (int c = 0; c < 8; ++c) s += d_.alpha[c] * Eigen::Map<const Eigen::Vector3d>(params[c]);
    const Eigen::Vector3d e = R_ * s + t_ - Eigen::Vector3d(d_.target.x, d_.target.y, d_.target.z);
    const Eigen::Vector3d mvec(d_.normal.x, d_.normal.y, d_.normal.z);
    const double sp = std::sqrt(static_cast<double>(d_.sp2)), spp = std::sqrt(static_cast<double>(d_.spp2));
    res[0] = sp * mvec.dot(e);
    Eigen::Map<Eigen::Vector3d>(res + 1) = spp * e;
    if (jac) {
      const Eigen::RowVector3d mr = sp * (mvec.transpose() * R_);
      for (int c = 0; c < 8; ++c) {
        if (!jac[c]) continue;
        Eigen::Map<Eigen::Matrix<double, 4, 3, Eigen::RowMajor>> J(jac[c]);
        J.row(0) = d_.alpha[c] * mr;
        J.bottomRows<3>() = (d_.alpha[c] * spp) * R_;
      }
    }
    return true;
  }

 private:
  DataTerm d_;
  Eigen::Matrix3d R_;
  Eigen::Vector3d t_;
};

struct ArapFunctor {
  Eigen::Vector3d d;
  double sw;
  template <typename T>
  bool operator()(const T* ti, const T* tj, const T* qi, T* r) const {
    const T dd[3] = {T(d.x()), T(d.y()), T(d.z())};
    T e[3];
    ceres::UnitQuaternionRotatePoint(qi, dd, e);
    for (int k = 0; k < 3; ++k) r[k] = T(sw) * ((ti[k] - tj[k]) - e[k]);
    return true;
  }
};

struct ConFunctor {
  Eigen::Vector3d t0;
  double sw;
  template <typename T>
  bool operator()(const T* t, T* r) const {
    for (int k = 0; k < 3; ++k) r[k] = T(sw) * (t[k] - T(t0[k]));
    return true;
  }
};

Status SolveCeres(const NonRigidSolverOptions& o, const GridDeformationField::Impl& m, Prepared& pr, NonRigidReport* rep) {
  const int n = pr.num_nodes;
  std::vector<double> pos(3 * static_cast<std::size_t>(n)), rot(4 * static_cast<std::size_t>(n));
  const std::vector<Float3>& p0 = m.pos;
  for (int i = 0; i < n; ++i) {
    pos[3 * i + 0] = p0[i].x;
    pos[3 * i + 1] = p0[i].y;
    pos[3 * i + 2] = p0[i].z;
    const Quat4& q = m.rot[i];
    rot[4 * i + 0] = q.w;
    rot[4 * i + 1] = q.x;
    rot[4 * i + 2] = q.y;
    rot[4 * i + 3] = q.z;
  }
  ceres::Problem::Options po;
  po.manifold_ownership = ceres::TAKE_OWNERSHIP;
  ceres::Problem problem(po);
  for (int i = 0; i < n; ++i) problem.AddParameterBlock(&pos[3 * i], 3);
  Eigen::Matrix3d R;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) R(r, c) = pr.R[3 * r + c];
  const Eigen::Vector3d t(pr.t[0], pr.t[1], pr.t[2]);
  // Terms: host copies (CPU backend: the buffer is host memory).
  const DataTerm* terms = pr.terms.data();
  for (std::int64_t k = 0; k < pr.num_terms; ++k) {
    const DataTerm& d = terms[k];
    double* b[8];
    for (int c = 0; c < 8; ++c) b[c] = &pos[3 * static_cast<std::size_t>(d.node[c])];
    problem.AddResidualBlock(new DataCost(d, R, t), nullptr, b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]);
  }
  std::vector<bool> rot_used(static_cast<std::size_t>(n), false);
  const ArapEdgeT* edges = pr.edges.data();
  if (o.w_reg > 0) {
    for (std::size_t k = 0; k < pr.edges.size(); ++k) {
      const ArapEdgeT& e = edges[k];
      const Float3& gi = m.rest[static_cast<std::size_t>(e.i)];
      const Float3& gj = m.rest[static_cast<std::size_t>(e.j)];
      auto* f = new ceres::AutoDiffCostFunction<ArapFunctor, 3, 3, 3, 4>(
          new ArapFunctor{Eigen::Vector3d(gi.x - gj.x, gi.y - gj.y, gi.z - gj.z), std::sqrt(o.w_reg)});
      problem.AddResidualBlock(f, nullptr, &pos[3 * static_cast<std::size_t>(e.i)], &pos[3 * static_cast<std::size_t>(e.j)],
                               &rot[4 * static_cast<std::size_t>(e.i)]);
      rot_used[static_cast<std::size_t>(e.i)] = true;
    }
  }
  for (int i = 0; i < n; ++i)
    if (rot_used[static_cast<std::size_t>(i)]) problem.SetManifold(&rot[4 * i], new ceres::QuaternionManifold);
  if (o.w_con > 0) {
    for (int i = 0; i < n; ++i) {
      auto* f = new ceres::AutoDiffCostFunction<ConFunctor, 3, 3>(
          new ConFunctor{Eigen::Vector3d(p0[i].x, p0[i].y, p0[i].z), std::sqrt(o.w_con)});
      problem.AddResidualBlock(f, nullptr, &pos[3 * i]);
    }
  }
  ceres::Solver::Options so;
  if (o.ceres_sparse_cholesky) {
    so.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
  } else {
    so.linear_solver_type = ceres::CGNR;
    so.preconditioner_type = ceres::JACOBI;
    so.max_linear_solver_iterations = o.ceres_cg_iterations;
  }
  so.minimizer_type = ceres::TRUST_REGION;
  so.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  int total = 0;
  for (int k : o.iterations_per_level()) total += k;
  so.max_num_iterations = total;
  so.num_threads = o.ceres_threads > 0 ? o.ceres_threads : pr.ctx.num_threads();
  so.function_tolerance = 1e-10;
  so.gradient_tolerance = 1e-20;
  so.parameter_tolerance = 1e-12;
  so.logging_type = ceres::SILENT;
  so.minimizer_progress_to_stdout = false;
  ceres::Solver::Summary sum;
  ceres::Solve(so, &problem, &sum);
  if (sum.termination_type == ceres::FAILURE)
    return InternalError("NonRigidSolver (Ceres): " + sum.message);
  rep->iterations = static_cast<int>(sum.iterations.size()) - 1;
  rep->accepted = sum.num_successful_steps;
  rep->ceres_preprocess_s = sum.preprocessor_time_in_seconds;
  rep->ceres_evaluate_s = sum.residual_evaluation_time_in_seconds + sum.jacobian_evaluation_time_in_seconds;
  rep->ceres_linear_s = sum.linear_solver_time_in_seconds;
  rep->nodes_per_level = {n};
  Float3* pp = pr.pos.data();
  Quat4* rr = pr.rot.data();
  for (int i = 0; i < n; ++i) {
    pp[i] = {static_cast<float>(pos[3 * i]), static_cast<float>(pos[3 * i + 1]), static_cast<float>(pos[3 * i + 2])};
    rr[i] = kernels::QuatNormalize(Quat4{static_cast<float>(rot[4 * i]), static_cast<float>(rot[4 * i + 1]),
                                         static_cast<float>(rot[4 * i + 2]), static_cast<float>(rot[4 * i + 3])});
  }
  return Status::Ok();
}

void FillCosts(NonRigidReport* rep, const double c[4]) {
  rep->final_dense = c[0];
  rep->final_sparse = c[1];
  rep->final_reg = c[2];
  rep->final_con = c[3];
  rep->final_cost = Sum4(c);
}

}  // namespace

Expected<NonRigidReport> NonRigidSolver::Evaluate(const GridDeformationField& field, const NonRigidProblem& problem) const {
  Prepared pr;
  NR_ASSIGN(pr, Prepare(options_, field, problem));
  NonRigidReport rep;
  double c[4];
  NRSLAM_RETURN_IF_ERROR(Cost(pr, false, c));
  FillCosts(&rep, c);
  rep.initial_cost = rep.final_cost;
  rep.dense_terms = static_cast<std::size_t>(pr.num_dense);
  rep.sparse_terms = pr.sparse_terms;
  rep.skipped = pr.skipped;
  rep.arap_edges = pr.edges.size();
  rep.backend = field.context().backend();
  return rep;
}

Expected<NonRigidReport> NonRigidSolver::Solve(GridDeformationField& field, const NonRigidProblem& problem) const {
  if (field.num_nodes() == 0) return FailedPrecondition("NonRigidSolver: the field has no active node");
  const Context& ctx = field.context();
  NonRigidMethod method = options_.method;
  if (method == NonRigidMethod::kAuto) method = ctx.is_cuda() ? NonRigidMethod::kGaussNewtonPcg : NonRigidMethod::kCeres;
  if (method == NonRigidMethod::kCeres && ctx.is_cuda())
    return Unavailable("NonRigidSolver: the Ceres method runs on the CPU backend only (the field is on CUDA)");
  Prepared pr;
  NR_ASSIGN(pr, Prepare(options_, field, problem));
  NonRigidReport rep;
  rep.method = std::string(ToString(method));
  rep.backend = ctx.backend();
  rep.dense_terms = static_cast<std::size_t>(pr.num_dense);
  rep.sparse_terms = pr.sparse_terms;
  rep.skipped = pr.skipped;
  rep.arap_edges = pr.edges.size();
  double c0[4];
  NRSLAM_RETURN_IF_ERROR(Cost(pr, false, c0));
  rep.initial_cost = Sum4(c0);
  if (method == NonRigidMethod::kCeres)
    NRSLAM_RETURN_IF_ERROR(SolveCeres(options_, field.impl(), pr, &rep));
  else
    NRSLAM_RETURN_IF_ERROR(SolveGaussNewton(options_, field.impl(), pr, &rep));
  double c1[4];
  NRSLAM_RETURN_IF_ERROR(Cost(pr, false, c1));
  if (!(Sum4(c1) <= rep.initial_cost)) {
    // Never return a state worse than the start (Ceres' float round-trip could): keep the field.
    FillCosts(&rep, c0);
    return rep;
  }
  FillCosts(&rep, c1);
  auto& m = field.impl();
  NRSLAM_RETURN_IF_ERROR(pr.pos.Download(m.pos));
  NRSLAM_RETURN_IF_ERROR(pr.rot.Download(m.rot));
  NRSLAM_RETURN_IF_ERROR(m.UploadState());
  return rep;
}

}  // namespace nrslam
