// CPU (TBB) backend of the TSDF volume: the shared element functions in parallel loops.
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>
#include <tbb/parallel_scan.h>

#include <atomic>

#include "backends/volume_ops.hpp"
#include "context_impl.hpp"
#include "kernels/mc_table.hpp"

namespace nrslam::backends::cpu {
namespace {

// In-place exclusive scan of n values; out[n] receives the total.
void ExclusiveScan(std::uint32_t* v, std::size_t n) {
  const std::uint64_t total = tbb::parallel_scan(
      tbb::blocked_range<std::size_t>(0, n, 1 << 16), std::uint64_t{0},
      [&](const tbb::blocked_range<std::size_t>& r, std::uint64_t sum, bool is_final) {
        for (std::size_t i = r.begin(); i < r.end(); ++i) {
          const std::uint32_t x = v[i];
          if (is_final) v[i] = static_cast<std::uint32_t>(sum);
          sum += x;
        }
        return sum;
      },
      [](std::uint64_t a, std::uint64_t b) { return a + b; });
  v[n] = static_cast<std::uint32_t>(total);
}

}  // namespace

Status Integrate(const Context& ctx, const kernels::IntegrateArgs& a, IntegrateResult* r) {
  std::atomic<std::size_t> updated{0}, fresh{0};
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, a.vol.num_voxels, 8192), [&](const auto& range) {
      std::size_t u = 0, f = 0;
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        const int k = kernels::IntegrateVoxel(a, i);
        u += k > 0 ? 1 : 0;
        f += k == 2 ? 1 : 0;
      }
      updated += u;
      fresh += f;
    });
  });
  r->updated = updated.load();
  r->fresh = fresh.load();
  return Status::Ok();
}

Status McCount(const Context& ctx, const kernels::McArgs& a, const McScratch& s, McCounts* c) {
  const kernels::McTable& table = kernels::MarchingCubesTable();
  const std::size_t n = a.num_voxels;
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, 4096), [&](const auto& range) {
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        int x, y, z;
        kernels::VoxelCoords(a.grid, i, &x, &y, &z);
        for (int axis = 0; axis < 3; ++axis) s.edge_ids[3 * i + axis] = kernels::McEdgeHasVertex(a, x, y, z, axis) ? 1u : 0u;
        const int cube = kernels::McCellCase(a, x, y, z);
        s.cell_offsets[i] = cube < 0 ? 0u : static_cast<std::uint32_t>(table.count[cube]);
      }
    });
    ExclusiveScan(s.edge_ids, 3 * n);
    ExclusiveScan(s.cell_offsets, n);
  });
  c->vertices = s.edge_ids[3 * n];
  c->triangles = s.cell_offsets[n];
  return Status::Ok();
}

Status McEmit(const Context& ctx, const kernels::McArgs& a, const McScratch& s, const McCounts& c, const McOutputs& o) {
  const kernels::McTable& table = kernels::MarchingCubesTable();
  const std::size_t n = a.num_voxels;
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, 4096), [&](const auto& range) {
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        int x, y, z;
        kernels::VoxelCoords(a.grid, i, &x, &y, &z);
        for (int axis = 0; axis < 3; ++axis) {
          const std::size_t k = 3 * i + axis;
          if (s.edge_ids[k + 1] == s.edge_ids[k]) continue;
          const std::uint32_t v = s.edge_ids[k];
          kernels::McEdgeVertex(a, x, y, z, axis, o.positions + v, o.normals + v, o.colors + v,
                                o.channels != nullptr ? o.channels + v : nullptr, c.vertices);
        }
        const std::uint32_t t0 = s.cell_offsets[i];
        const std::uint32_t nt = s.cell_offsets[i + 1] - t0;
        if (nt == 0) continue;
        const int cube = kernels::McCellCase(a, x, y, z);
        for (std::uint32_t t = 0; t < nt; ++t)
          for (int k = 0; k < 3; ++k) {
            const int e = table.edges[cube][3 * t + k];
            o.triangles[3 * (t0 + t) + k] = static_cast<std::int32_t>(s.edge_ids[kernels::McEdgeSlot(a.grid, x, y, z, e)]);
          }
      }
    });
  });
  return Status::Ok();
}

Status FillVolume(const Context& ctx, const kernels::VolumeData& v, bool reset, int channel, float value,
                  bool observed_only) {
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, v.num_voxels, 16384), [&](const auto& range) {
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        if (reset) {
          v.tsdf[i] = 1.0f;
          v.weight[i] = 0.0f;
          v.color[i] = Float3{};
          for (int c = 0; c < v.num_channels; ++c) v.channels[static_cast<std::size_t>(c) * v.num_voxels + i] = 0.0f;
        } else if (!observed_only || v.weight[i] > 0.0f) {
          v.channels[static_cast<std::size_t>(channel) * v.num_voxels + i] = value;
        }
      }
    });
  });
  return Status::Ok();
}

Status VoxelCentres(const Context& ctx, const kernels::VolumeGrid& g, Float3* out) {
  const std::size_t n = static_cast<std::size_t>(g.nx) * g.ny * g.nz;
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, 16384), [&](const auto& range) {
      for (std::size_t i = range.begin(); i < range.end(); ++i) {
        int x, y, z;
        kernels::VoxelCoords(g, i, &x, &y, &z);
        out[i] = kernels::VoxelCentre(g, x, y, z);
      }
    });
  });
  return Status::Ok();
}

}  // namespace nrslam::backends::cpu
