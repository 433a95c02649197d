// CPU (TBB) backend of the volumetric non-rigid tracker: the shared element functions in parallel
// loops; scatters into per-thread buffers that are summed afterwards.
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <limits>
#include <vector>

#include "backends/nonrigid_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cpu {
namespace {

using Range = tbb::blocked_range<std::int64_t>;

struct PlainAdd {
  void operator()(float* a, float v) const { *a += v; }
};

// Runs body(range, float* local_buffer) with per-thread zeroed buffers of n floats; sums into out.
template <typename Body>
void ScatterReduce(const Context& ctx, std::int64_t items, std::int64_t grain, std::int64_t n, float* out, Body body) {
  tbb::enumerable_thread_specific<std::vector<float>> local([n] { return std::vector<float>(static_cast<std::size_t>(n), 0.f); });
  ctx.impl().Run([&] {
    tbb::parallel_for(Range(0, items, grain), [&](const Range& r) { body(r, local.local().data()); });
  });
  bool first = true;
  for (auto& buf : local) {
    if (first) {
      std::copy(buf.begin(), buf.end(), out);
      first = false;
    } else {
      for (std::int64_t i = 0; i < n; ++i) out[i] += buf[static_cast<std::size_t>(i)];
    }
  }
  if (first) std::fill(out, out + n, 0.f);
}

template <typename F>
void ParallelFor(const Context& ctx, std::int64_t n, std::int64_t grain, F f) {
  ctx.impl().Run([&] {
    tbb::parallel_for(Range(0, n, grain), [&](const Range& r) {
      for (std::int64_t i = r.begin(); i < r.end(); ++i) f(i);
    });
  });
}

}  // namespace

Status FieldApply(const Context& ctx, const kernels::GridView& g, const Float3* points, const Float3* normals,
                  std::int64_t n, Float3* out, Float3* out_normals, std::int64_t counts[2], std::int64_t* first_bad) {
  std::atomic<std::int64_t> partial{0}, uncovered{0}, bad{std::numeric_limits<std::int64_t>::max()};
  ctx.impl().Run([&] {
    tbb::parallel_for(Range(0, n, 4096), [&](const Range& r) {
      std::int64_t lp = 0, lu = 0;
      for (std::int64_t i = r.begin(); i < r.end(); ++i) {
        const Float3 p = points[i];
        if (!kernels::Finite3(p)) {
          std::int64_t cur = bad.load();
          while (i < cur && !bad.compare_exchange_weak(cur, i)) {
          }
          out[i] = p;
          if (out_normals) out_normals[i] = normals[i];
          continue;
        }
        const int code = kernels::FieldApply(g, p, normals ? normals + i : nullptr, out + i,
                                             out_normals ? out_normals + i : nullptr);
        lp += code == 1;
        lu += code == 2;
      }
      partial += lp;
      uncovered += lu;
    });
  });
  counts[0] = partial.load();
  counts[1] = uncovered.load();
  const std::int64_t b = bad.load();
  *first_bad = b == std::numeric_limits<std::int64_t>::max() ? -1 : b;
  return Status::Ok();
}

Status IcpReduce(const Context& ctx, const kernels::IcpArgs& a, double sums[kernels::kIcpSums]) {
  using Sums = std::array<double, kernels::kIcpSums>;
  const std::int64_t m = (a.num_points + a.stride - 1) / a.stride;
  Sums zero{};
  Sums total;
  ctx.impl().Run([&] {
    total = tbb::parallel_reduce(
        Range(0, m, 4096), zero,
        [&](const Range& r, Sums s) {
          float J[6], res;
          for (std::int64_t k = r.begin(); k < r.end(); ++k)
            if (kernels::IcpTerm(a, k * a.stride, J, &res)) kernels::IcpAccumulate(J, res, s.data());
          return s;
        },
        [](Sums x, const Sums& y) {
          for (int i = 0; i < kernels::kIcpSums; ++i) x[i] += y[i];
          return x;
        });
  });
  for (int i = 0; i < kernels::kIcpSums; ++i) sums[i] = total[i];
  return Status::Ok();
}

Status Downsample(const Context& ctx, const float* src, int sw, int sh, float* dst, int dw, int dh, float min_d,
                  float max_d, float max_jump) {
  ParallelFor(ctx, static_cast<std::int64_t>(dw) * dh, 8192, [&](std::int64_t i) {
    const int u = static_cast<int>(i % dw), v = static_cast<int>(i / dw);
    dst[i] = kernels::DownsamplePixel(src, sw, sh, u, v, min_d, max_d, max_jump);
  });
  return Status::Ok();
}

Status Associate(const Context& ctx, const kernels::AssocArgs& a, std::int64_t counts[5]) {
  using C = std::array<std::int64_t, 5>;
  C total;
  ctx.impl().Run([&] {
    total = tbb::parallel_reduce(
        Range(0, a.num_points, 4096), C{},
        [&](const Range& r, C c) {
          for (std::int64_t i = r.begin(); i < r.end(); ++i) ++c[kernels::AssociateSample(a, i)];
          return c;
        },
        [](C x, const C& y) {
          for (int i = 0; i < 5; ++i) x[i] += y[i];
          return x;
        });
  });
  for (int i = 0; i < 5; ++i) counts[i] = total[i];
  return Status::Ok();
}

Status BuildDenseTerms(const Context&, const kernels::GridView& g, const Float3* points, const DenseMatch* matches,
                       std::int64_t n, float w_plane2, float w_point2, kernels::DataTerm* terms, std::int64_t* count,
                       std::int64_t* incomplete) {
  // Serial: keeps the sample order (the CPU result is the reference).
  std::int64_t c = 0, inc = 0;
  for (std::int64_t i = 0; i < n; ++i) {
    bool bad_cell = false;
    if (kernels::MakeDenseTerm(g, points[i], matches[i], w_plane2, w_point2, terms + c, &bad_cell)) ++c;
    inc += bad_cell;
  }
  *count = c;
  *incomplete = inc;
  return Status::Ok();
}

Status EnergyCost(const Context& ctx, const kernels::EnergyView& v, std::int64_t num_dense, double out[4]) {
  auto sum = [&](std::int64_t b, std::int64_t e, auto f) {
    double s = 0;
    ctx.impl().Run([&] {
      s = tbb::parallel_reduce(
          Range(b, e, 4096), 0.0,
          [&](const Range& r, double acc) {
            for (std::int64_t i = r.begin(); i < r.end(); ++i) acc += static_cast<double>(f(i));
            return acc;
          },
          [](double x, double y) { return x + y; });
    });
    return s;
  };
  out[0] = sum(0, num_dense, [&](std::int64_t i) { return kernels::TermCost(v, v.terms[i]); });
  out[1] = sum(num_dense, v.num_terms, [&](std::int64_t i) { return kernels::TermCost(v, v.terms[i]); });
  out[2] = sum(0, v.num_edges, [&](std::int64_t i) { return kernels::EdgeCost(v, v.edges[i]); });
  out[3] = v.w_con > 0 ? sum(0, v.num_nodes, [&](std::int64_t i) { return kernels::ConCost(v, static_cast<int>(i)); }) : 0.0;
  return Status::Ok();
}

Status GradDiag(const Context& ctx, const kernels::EnergyView& v, float* g, float* diag) {
  const std::int64_t n6 = 6ll * v.num_nodes;
  // g and diag interleaved in one buffer of 12 N floats per thread.
  std::vector<float> both(static_cast<std::size_t>(2 * n6));
  const std::int64_t items = v.num_terms + v.num_edges;
  ScatterReduce(ctx, items, 2048, 2 * n6, both.data(), [&](const Range& r, float* buf) {
    PlainAdd add;
    for (std::int64_t k = r.begin(); k < r.end(); ++k) {
      if (k < v.num_terms)
        kernels::TermGradDiag(v, v.terms[k], buf, buf + n6, add);
      else
        kernels::EdgeGradDiag(v, v.edges[k - v.num_terms], buf, buf + n6, add);
    }
  });
  std::copy(both.begin(), both.begin() + n6, g);
  std::copy(both.begin() + n6, both.end(), diag);
  if (v.w_con > 0)
    for (int i = 0; i < v.num_nodes; ++i) kernels::ConGradDiag(v, i, g, diag);
  return Status::Ok();
}

Status ApplyJtJ(const Context& ctx, const kernels::EnergyView& v, const float* p, float* q) {
  const std::int64_t n6 = 6ll * v.num_nodes;
  const std::int64_t items = v.num_terms + v.num_edges;
  ScatterReduce(ctx, items, 2048, n6, q, [&](const Range& r, float* buf) {
    PlainAdd add;
    for (std::int64_t k = r.begin(); k < r.end(); ++k) {
      if (k < v.num_terms)
        kernels::TermApply(v, v.terms[k], p, buf, add);
      else
        kernels::EdgeApply(v, v.edges[k - v.num_terms], p, buf, add);
    }
  });
  if (v.w_con > 0)
    for (int i = 0; i < v.num_nodes; ++i) kernels::ConApply(v, i, p, q);
  return Status::Ok();
}

Status Prolong(const Context& ctx, const kernels::ProlongEntry* e, std::int64_t num_fine, const float* coarse,
               float* fine) {
  ParallelFor(ctx, num_fine, 2048, [&](std::int64_t i) {
    float acc[6] = {0, 0, 0, 0, 0, 0};
    for (int c = 0; c < 8; ++c) {
      const std::int32_t j = e[i].coarse[c];
      if (j < 0) continue;
      for (int k = 0; k < 6; ++k) acc[k] += e[i].w[c] * coarse[6 * j + k];
    }
    for (int k = 0; k < 6; ++k) fine[6 * i + k] = acc[k];
  });
  return Status::Ok();
}

Status Restrict(const Context& ctx, const kernels::ProlongEntry* e, std::int64_t num_fine, const float* fine,
                float* coarse, std::int64_t num_coarse, bool squared) {
  ScatterReduce(ctx, num_fine, 2048, 6 * num_coarse, coarse, [&](const Range& r, float* buf) {
    for (std::int64_t i = r.begin(); i < r.end(); ++i)
      for (int c = 0; c < 8; ++c) {
        const std::int32_t j = e[i].coarse[c];
        if (j < 0) continue;
        const float w = squared ? e[i].w[c] * e[i].w[c] : e[i].w[c];
        for (int k = 0; k < 6; ++k) buf[6 * j + k] += w * fine[6 * i + k];
      }
  });
  return Status::Ok();
}

Status Dot(const Context& ctx, const float* a, const float* b, std::int64_t n, double* out) {
  ctx.impl().Run([&] {
    *out = tbb::parallel_reduce(
        Range(0, n, 16384), 0.0,
        [&](const Range& r, double acc) {
          for (std::int64_t i = r.begin(); i < r.end(); ++i) acc += static_cast<double>(a[i]) * b[i];
          return acc;
        },
        [](double x, double y) { return x + y; });
  });
  return Status::Ok();
}

Status Axpy(const Context& ctx, std::int64_t n, float alpha, const float* x, float* y) {
  ParallelFor(ctx, n, 16384, [&](std::int64_t i) { y[i] += alpha * x[i]; });
  return Status::Ok();
}
Status Xpby(const Context& ctx, std::int64_t n, const float* z, float beta, float* p) {
  ParallelFor(ctx, n, 16384, [&](std::int64_t i) { p[i] = z[i] + beta * p[i]; });
  return Status::Ok();
}
Status Precondition(const Context& ctx, std::int64_t n, const float* r, const float* diag, float lambda, float eps,
                    float* z) {
  ParallelFor(ctx, n, 16384, [&](std::int64_t i) { z[i] = r[i] / ((1.f + lambda) * diag[i] + eps); });
  return Status::Ok();
}
Status AddDamping(const Context& ctx, std::int64_t n, const float* p, const float* diag, float lambda, float eps,
                  float* q) {
  ParallelFor(ctx, n, 16384, [&](std::int64_t i) { q[i] += (lambda * diag[i] + eps) * p[i]; });
  return Status::Ok();
}
Status Fill(const Context& ctx, std::int64_t n, float value, float* x) {
  ParallelFor(ctx, n, 16384, [&](std::int64_t i) { x[i] = value; });
  return Status::Ok();
}
Status UpdateNodes(const Context& ctx, std::int64_t num_nodes, const Float3* pos, const Quat4* rot, const float* delta,
                   Float3* out_pos, Quat4* out_rot) {
  ParallelFor(ctx, num_nodes, 4096,
              [&](std::int64_t i) { kernels::NodeUpdate(pos[i], rot[i], delta + 6 * i, out_pos + i, out_rot + i); });
  return Status::Ok();
}

}  // namespace nrslam::backends::cpu
