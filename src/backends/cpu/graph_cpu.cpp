// CPU (TBB) backend of the deformation graph: the shared element functions in parallel loops.
#include <tbb/parallel_for.h>

#include <atomic>
#include <limits>

#include "backends/backend_ops.hpp"
#include "context_impl.hpp"

namespace nrslam::backends::cpu {

Status ComputeSkinning(const Context& ctx, const SkinningArgs& a, SkinningResult* r) {
  std::atomic<std::size_t> unbound{0}, recomputed{0}, unbound_before{0};
  std::atomic<std::int64_t> first_bad{std::numeric_limits<std::int64_t>::max()};
  // Grain 128: a SLAM frame skins a few hundred match points several times per frame; in one chunk
  // of 2048 they ran on one thread (the result does not depend on the split).
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, a.num_points, 128), [&](const auto& range) {
      std::int32_t ids[kernels::kMaxK + 1];
      float d2[kernels::kMaxK + 1];
      std::size_t local_unbound = 0, local_recomputed = 0, local_before = 0;
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        const Float3 p = a.points[i];
        std::int32_t* oi = a.out_ids + i * a.k;
        float* ow = a.out_w + i * a.k;
        if (a.filter.marked != nullptr) {
          if (kernels::IsFinite(p.x) && kernels::IsFinite(p.y) && kernels::IsFinite(p.z) &&
              !kernels::CellMarked(a.filter, p))
            continue;
          ++local_recomputed;
          local_before += oi[0] < 0 ? 1 : 0;
        }
        if (!kernels::IsFinite(p.x) || !kernels::IsFinite(p.y) || !kernels::IsFinite(p.z)) {
          std::int64_t cur = first_bad.load();
          const auto ii = static_cast<std::int64_t>(i);
          while (ii < cur && !first_bad.compare_exchange_weak(cur, ii)) {
          }
          kernels::SkinningWeights(0, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
          continue;
        }
        const int c = kernels::KnnQuery(a.grid, p, a.continuous ? a.k + 1 : a.k, a.max_d2, -1, ids, d2);
        if (c == 0) ++local_unbound;
        kernels::SkinningWeights(c, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
      }
      unbound += local_unbound;
      recomputed += local_recomputed;
      unbound_before += local_before;
    });
  });
  r->num_unbound = unbound.load();
  r->num_recomputed = a.filter.marked != nullptr ? recomputed.load() : a.num_points;
  r->num_unbound_before = unbound_before.load();
  const std::int64_t fb = first_bad.load();
  r->first_nonfinite = fb == std::numeric_limits<std::int64_t>::max() ? -1 : fb;
  return Status::Ok();
}

Status InverseWarp(const Context& ctx, const InverseWarpArgs& ia, SkinningResult* r) {
  const SkinningArgs& a = ia.skin;
  std::atomic<std::int64_t> first_bad{std::numeric_limits<std::int64_t>::max()};
  std::atomic<std::size_t> unbound{0};
  // Chunks of 16 points: a frame's few hundred matches (each ~1.5 us of queries) over all threads.
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, a.num_points, 16), [&](const auto& range) {
      std::int32_t ids[kernels::kMaxK + 1];
      float d2[kernels::kMaxK + 1];
      std::size_t local_unbound = 0;
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        const Float3 y = a.points[i];
        std::int32_t* oi = a.out_ids + i * a.k;
        float* ow = a.out_w + i * a.k;
        if (!kernels::IsFinite(y.x) || !kernels::IsFinite(y.y) || !kernels::IsFinite(y.z)) {
          std::int64_t cur = first_bad.load();
          const auto ii = static_cast<std::int64_t>(i);
          while (ii < cur && !first_bad.compare_exchange_weak(cur, ii)) {
          }
          kernels::SkinningWeights(0, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
          ia.canonical[i] = y;
          continue;
        }
        Float3 x = y;
        int c = 0;
        for (int it = 0; it <= ia.iterations; ++it) {
          c = kernels::KnnQuery(a.grid, x, a.continuous ? a.k + 1 : a.k, a.max_d2, -1, ids, d2);
          kernels::SkinningWeights(c, a.k, d2, ids, a.inv_two_sigma2, a.min_weight, a.continuous, a.max_d2, oi, ow);
          if (it == ia.iterations) break;  // the final skinning, of the final x
          double o[3] = {0, 0, 0};
          for (int k = 0; k < a.k; ++k) {
            if (oi[k] < 0) continue;
            const double w = ow[k];
            const Float3 d = ia.displacements[oi[k]];
            o[0] += w * static_cast<double>(d.x);
            o[1] += w * static_cast<double>(d.y);
            o[2] += w * static_cast<double>(d.z);
          }
          x = {y.x - static_cast<float>(o[0]), y.y - static_cast<float>(o[1]), y.z - static_cast<float>(o[2])};
        }
        if (c == 0) ++local_unbound;
        ia.canonical[i] = x;
      }
      unbound += local_unbound;
    });
  });
  r->num_unbound = unbound.load();
  r->num_recomputed = a.num_points;
  const std::int64_t fb = first_bad.load();
  r->first_nonfinite = fb == std::numeric_limits<std::int64_t>::max() ? -1 : fb;
  return Status::Ok();
}

Status WarpPoints(const Context& ctx, const WarpArgs& a) {
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, a.num_points, 8192), [&](const auto& range) {
      const int k = a.k;
      for (std::size_t i = range.begin(); i < range.end(); ++i)
        a.out_points[i] = kernels::WarpByDisplacement(a.points[i], a.ids + i * k, a.w + i * k, k, a.displacements);
    });
  });
  return Status::Ok();
}

Status WarpDualQuaternion(const Context& ctx, const WarpArgs& a) {
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, a.num_points, 4096), [&](const auto& range) {
      const int k = a.k;
      const bool normals = a.normals != nullptr && a.out_normals != nullptr;
      for (std::size_t i = range.begin(); i < range.end(); ++i)
        kernels::WarpByDualQuaternions(a.points[i], normals ? a.normals + i : nullptr, a.ids + i * k, a.w + i * k, k,
                                       a.transforms, a.out_points + i, normals ? a.out_normals + i : nullptr);
    });
  });
  return Status::Ok();
}

}  // namespace nrslam::backends::cpu
