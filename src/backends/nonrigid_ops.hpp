// Internal: backend entry points of the volumetric non-rigid tracker (grid field, ICP, dense
// association, Gauss-Newton / PCG operators). Pointers in the memory of the context's backend.
#pragma once

#include <cstddef>
#include <cstdint>

#include "kernels/nonrigid_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam::backends {

#define NRSLAM_NONRIGID_OPS                                                                                      \
  /* counts[0] = partial cells, counts[1] = uncovered; first_bad = first non-finite point or -1 */             \
  Status FieldApply(const Context& ctx, const kernels::GridView& g, const Float3* points, const Float3* normals, \
                    std::int64_t n, Float3* out, Float3* out_normals, std::int64_t counts[2],                   \
                    std::int64_t* first_bad);                                                                   \
  Status IcpReduce(const Context& ctx, const kernels::IcpArgs& a, double sums[kernels::kIcpSums]);              \
  Status Downsample(const Context& ctx, const float* src, int sw, int sh, float* dst, int dw, int dh,           \
                    float min_d, float max_d, float max_jump);                                                  \
  /* counts: kept, no depth, distance, normal, view */                                                          \
  Status Associate(const Context& ctx, const kernels::AssocArgs& a, std::int64_t counts[5]);                    \
  /* Compacts accepted samples into terms (capacity n); *count terms, *incomplete skipped. */                   \
  Status BuildDenseTerms(const Context& ctx, const kernels::GridView& g, const Float3* points,                  \
                         const DenseMatch* matches, std::int64_t n, float w_plane2, float w_point2,             \
                         kernels::DataTerm* terms, std::int64_t* count, std::int64_t* incomplete);              \
  /* out: dense, sparse, reg, con (weighted); terms [0, num_dense) are dense */                                 \
  Status EnergyCost(const Context& ctx, const kernels::EnergyView& v, std::int64_t num_dense, double out[4]);    \
  Status GradDiag(const Context& ctx, const kernels::EnergyView& v, float* g, float* diag);                     \
  Status ApplyJtJ(const Context& ctx, const kernels::EnergyView& v, const float* p, float* q);                   \
  Status Prolong(const Context& ctx, const kernels::ProlongEntry* e, std::int64_t num_fine, const float* coarse, \
                 float* fine);                                                                                  \
  /* coarse = P^T fine (squared = true: weights squared, for the diagonal); coarse zeroed first */              \
  Status Restrict(const Context& ctx, const kernels::ProlongEntry* e, std::int64_t num_fine, const float* fine, \
                  float* coarse, std::int64_t num_coarse, bool squared);                                        \
  Status Dot(const Context& ctx, const float* a, const float* b, std::int64_t n, double* out);                  \
  /* y += alpha x */                                                                                            \
  Status Axpy(const Context& ctx, std::int64_t n, float alpha, const float* x, float* y);                       \
  /* p = z + beta p */                                                                                          \
  Status Xpby(const Context& ctx, std::int64_t n, const float* z, float beta, float* p);                        \
  /* z = r / ((1 + lambda) diag + eps) */                                                                       \
  Status Precondition(const Context& ctx, std::int64_t n, const float* r, const float* diag, float lambda,      \
                      float eps, float* z);                                                                     \
  /* q += (lambda diag + eps) p */                                                                              \
  Status AddDamping(const Context& ctx, std::int64_t n, const float* p, const float* diag, float lambda,        \
                    float eps, float* q);                                                                       \
  Status Fill(const Context& ctx, std::int64_t n, float value, float* x);                                       \
  Status UpdateNodes(const Context& ctx, std::int64_t num_nodes, const Float3* pos, const Quat4* rot,           \
                     const float* delta, Float3* out_pos, Quat4* out_rot);

namespace cpu {
NRSLAM_NONRIGID_OPS
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
NRSLAM_NONRIGID_OPS
}  // namespace cuda
#endif

// Dispatch on ctx.backend().
#if NRSLAM_WITH_CUDA
#define NRSLAM_NONRIGID_DISPATCH(ctx, fn, ...) \
  ((ctx).is_cuda() ? ::nrslam::backends::cuda::fn(ctx, __VA_ARGS__) : ::nrslam::backends::cpu::fn(ctx, __VA_ARGS__))
#else
#define NRSLAM_NONRIGID_DISPATCH(ctx, fn, ...) ::nrslam::backends::cpu::fn(ctx, __VA_ARGS__)
#endif

}  // namespace nrslam::backends
