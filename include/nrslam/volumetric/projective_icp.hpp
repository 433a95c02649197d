// nrslam: rigid dense projective ICP, point-to-plane (pipeline 2 step 6: the global motion first).
//
// Model: points p_i with unit normals n_i (any frame "model"); data: a depth map (metres, row-major,
// 0 / NaN = no depth) with pinhole intrinsics. For a pose guess T (model -> camera) each model
// point is moved, projected, and paired with the back-projected depth pixel q it lands on
// (nearest pixel). Pairs are kept when |T p - q| < max_distance and the moved normal faces the
// camera (angle to the ray back to the camera below max_view_angle_deg). Gauss-Newton on
//     E(T) = sum_i ((R n_i) . (R p_i + t - q_i))^2,
// increments left-multiplied, T <- exp(xi) T, over a depth pyramid (coarse to fine; each level
// halves the resolution and reads every 4^level-th model point). The 6x6 normal equations are
// accumulated on the backend (TBB reduction / CUDA block reduction) and solved on the host.
#pragma once

#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

struct NRSLAM_EXPORT ProjectiveIcpOptions {
  int levels = 3;                       // pyramid levels, 1..5
  // Gauss-Newton iterations per level, coarsest first; size == levels (empty = {6, 4, 3} cut or
  // padded with 3 to `levels`). Each >= 1.
  std::vector<int> iterations;
  double max_distance = 0.02;           // metres, > 0 (at the finest level; doubled per coarser level)
  double max_view_angle_deg = 80;       // in (0, 90]
  double min_depth = 0.05, max_depth = 10.0;  // metres; valid depth range, 0 <= min < max
  // Stop a level when the increment is below these (rotation radians, translation metres).
  double stop_rotation = 1e-5, stop_translation = 1e-6;
  int min_inliers = 12;                 // fewer pairs than this at the finest level: kNotConverged. >= 6
  Status Validate() const;
  std::vector<int> iterations_per_level() const;
};

struct IcpResult {
  SE3 pose;                    // model -> camera
  int inliers = 0;             // pairs at the last iteration of the finest level
  double rms = 0;              // RMS point-to-plane residual of those pairs, metres
  int iterations = 0;          // Gauss-Newton iterations over all levels
  bool converged = false;      // the finest level stopped on the increment criterion
  bool degenerate = false;     // the normal equations were near-singular (plane, cylinder): the weak
                               // directions were damped and stay near the guess
  std::vector<int> inliers_per_level;  // last iteration of each level, coarsest first
};

class NRSLAM_EXPORT ProjectiveIcp {
 public:
  static Expected<ProjectiveIcp> Create(const Context& ctx, const ProjectiveIcpOptions& options = {});

  // `points`, `normals` and `depth` (intrinsics.width * height floats) in the context's memory.
  // Errors: size mismatches, buffers off the backend, invalid intrinsics, non-finite pose guess,
  // fewer than min_inliers pairs at the finest level (kNotConverged). Degenerate geometry is not
  // an error (IcpResult::degenerate).
  Expected<IcpResult> Align(const Buffer<Float3>& points, const Buffer<Float3>& normals, const Buffer<float>& depth,
                            const CameraIntrinsics& intrinsics, const SE3& guess = SE3()) const;

  const ProjectiveIcpOptions& options() const { return options_; }
  const Context& context() const { return ctx_; }

 private:
  Context ctx_;
  ProjectiveIcpOptions options_;
};

}  // namespace nrslam
