// nrslam: the grid deformation field of pipeline 2 (seed 001, PIPELINES.md "Pipeline 2" step 2).
//
// Grid points sit on a regular lattice of spacing s inside an axis-aligned box (the bounds). Each
// *active* grid point i has a rest position g_i (the lattice position), a position t_i and a
// rotation R_i (unit quaternion). A canonical point x moves by trilinear interpolation of the
// positions of the 8 corners of its cell, then the global rigid motion:
//     S(x) = R * sum_i alpha_i(x) t_i + t.
// With every t_i = g_i the sum is x exactly (trilinear weights reproduce linear functions), so a
// fresh field is the rigid motion (R, t). Normals move with the interpolated rotations: the
// sign-aligned, alpha-weighted sum of the corners' quaternions, normalised, then R.
//
// Sparse activation: only grid points near the surface are active (allocated). A corner of a
// point's cell that is not active is filled in as g_j + (mean of t_k - g_k over the cell's active
// corners), and its rotation ignored; a point whose cell has no active corner, or that lies
// outside the bounds, moves rigidly: S(x) = R x + t (counted in LastApplyStats::uncovered).
//
// Node insertion (InsertNodes): the seed's distance rule ("pouring rate" k) walks the new points
// in order and lets a point insert nodes when it lies farther than k from the last point that did;
// with fill_cells (default) every point whose cell still has an inactive corner inserts too, so
// the solver sees complete cells. A new node is initialised by extrapolating the current field
// from active nodes within `extrapolation_radius` (not the ones inserted in the same call):
//     t_j = sum_k w_k (t_k + R_k (g_j - g_k)) / sum_k w_k,   R_j = normalised sum_k w_k R_k,
// w_k = exp(-|g_j - g_k|^2 / (2 s^2)); with no such node, t_j = g_j and R_j = I (rest).
//
// Storage: a dense int32 index volume over the bounds (nx*ny*nz entries, -1 = inactive) plus the
// active nodes' arrays, all mirrored in the memory of the field's backend; host copies are kept
// current (the solver writes both).
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <memory>
#include <span>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"
#include "nrslam/volumetric/nonrigid_types.hpp"
#include "nrslam/volumetric/space_warp.hpp"

namespace nrslam {

struct NRSLAM_EXPORT GridDeformationFieldOptions {
  // Lattice spacing s, metres. > 0. Coarser than the TSDF voxels on purpose (the seed uses the
  // voxel size; 4-8 mm keeps the 640x480 problem small).
  double spacing = 0.006;
  // Axis-aligned bounds of the lattice in canonical coordinates, metres; bounds_max > bounds_min
  // on every axis. The lattice origin is bounds_min.
  Eigen::Vector3d bounds_min{-0.5, -0.5, 0.0};
  Eigen::Vector3d bounds_max{0.5, 0.5, 1.0};
  // Largest index volume (lattice points) allowed; the box / spacing must fit. >= 8.
  std::int64_t max_lattice_points = 64ll * 1024 * 1024;
  // The seed's "pouring rate" k, metres: a point inserts nodes only when farther than this from
  // the last point that did. >= 0; 0 = every point.
  double insertion_distance = 0.003;
  // Also insert for every point whose cell is not yet complete (all 8 corners active).
  bool fill_cells = true;
  // Active nodes within this distance of a new node extrapolate it, metres; 0 = 2 * spacing.
  double extrapolation_radius = 0.0;

  // Names the first bad field.
  Status Validate() const;
  double extrapolation_reach() const { return extrapolation_radius > 0 ? extrapolation_radius : 2.0 * spacing; }
};

// What the last Apply did (host counters).
struct GridApplyStats {
  std::size_t points = 0;
  std::size_t uncovered = 0;  // no active corner or outside the bounds: moved rigidly
  std::size_t partial = 0;    // some but not all corners active (inactive ones filled in)
};

struct GridInsertStats {
  int inserted = 0;           // new nodes
  int extrapolated = 0;       // of which initialised from active neighbours (the rest: rest pose)
  int trigger_points = 0;     // points that inserted nodes (distance rule or fill_cells)
  int outside = 0;            // points outside the bounds (ignored)
};

class NRSLAM_EXPORT GridDeformationField final : public SpaceWarp {
 public:
  GridDeformationField();
  ~GridDeformationField() override;
  GridDeformationField(GridDeformationField&&) noexcept;
  GridDeformationField& operator=(GridDeformationField&&) noexcept;
  GridDeformationField(const GridDeformationField&) = delete;
  GridDeformationField& operator=(const GridDeformationField&) = delete;

  // An empty field (no active node: Apply is the global rigid motion). Errors: invalid options,
  // invalid context, an index volume larger than max_lattice_points.
  static Expected<GridDeformationField> Create(const Context& ctx, const GridDeformationFieldOptions& options = {});

  // SpaceWarp: out = S(points); out_normals = R * R(x) * normals (unit). Buffers on the field's
  // backend; `out` may not alias `points`. Non-finite points are an error naming the first index.
  Status Apply(const Buffer<Float3>& points, Buffer<Float3>& out, const Buffer<Float3>* normals = nullptr,
               Buffer<Float3>* out_normals = nullptr) const override;
  // Host convenience (uploads, applies, downloads).
  Expected<std::vector<Eigen::Vector3f>> ApplyHost(std::span<const Eigen::Vector3f> points,
                                                   std::vector<Eigen::Vector3f>* out_normals = nullptr,
                                                   std::span<const Eigen::Vector3f> normals = {}) const;
  const GridApplyStats& last_apply_stats() const;

  // Inserts nodes for canonical `points` (host) by the rule above. Non-finite points: error.
  Expected<GridInsertStats> InsertNodes(std::span<const Eigen::Vector3f> points);
  // Activates the 8 corners of the cell of each point (no distance rule), same initialisation.
  Expected<GridInsertStats> ActivateCells(std::span<const Eigen::Vector3f> points);

  // Global rigid motion (R, t) of S.
  const SE3& global_motion() const;
  void SetGlobalMotion(const SE3& T);
  // (R, t) <- delta * (R, t): S'(x) = delta(S(x)) (e.g. the ICP increment).
  void ComposeGlobalMotion(const SE3& delta);

  int num_nodes() const;
  const Context& context() const;
  const GridDeformationFieldOptions& options() const;
  Eigen::Vector3i lattice_size() const;  // nx, ny, nz
  // Host copies (current): rest positions g_i, positions t_i, rotations R_i, lattice coordinates.
  const std::vector<Float3>& rest_positions() const;
  const std::vector<Float3>& positions() const;
  const std::vector<Quat4>& rotations() const;
  const std::vector<Eigen::Vector3i>& lattice_coords() const;
  // Lattice index of a node at lattice coordinates c, -1 when inactive or outside.
  int NodeAt(const Eigen::Vector3i& c) const;
  // Sets positions / rotations of every node (sizes must be num_nodes(); rotations normalised).
  Status SetNodeState(std::span<const Float3> positions, std::span<const Quat4> rotations);
  // Back to the rest pose (t_i = g_i, R_i = I); keeps the nodes and the global motion.
  Status ResetToRest();

  class Impl;
  Impl& impl();
  const Impl& impl() const;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam
