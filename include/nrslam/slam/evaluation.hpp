// nrslam: accuracy of StereoSlam against ground truth (sequences with gt/, see
// docs/sequence_format.md): 3D error of template points in view and camera trajectory error.
//
// Template point error. When StereoSlam creates a template point from pixel (u, v) of a frame, the
// frame's gt/canonical map names the true material point c_p seen there. At a later frame the point
// is "in view" when c_p is seen by that frame's GT (its gt/canonical map holds a pixel whose
// canonical position, refined to sub-pixel by a local linear fit, lies within `match_tolerance` of
// c_p); its true camera-frame position is the GT depth at that sub-pixel, and its error is the
// distance to nrslam's estimate R_t (x_p0 + sum w d) + t_t. The lookup is global (a hash grid over
// all GT pixels), so large errors are measured, not missed.
// Trajectory error (ATE): RMS of the camera-position differences; both trajectories share the
// world frame (the left camera at the first frame, or nrslam's initialising frame mapped through
// its GT pose), so no alignment is applied.
#pragma once

#include <Eigen/Core>
#include <memory>
#include <optional>
#include <vector>

#include "nrslam/core/camera.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/slam/stereo_slam.hpp"

namespace nrslam {

struct NRSLAM_EXPORT SlamEvaluationOptions {
  double match_tolerance = 2.5e-4;  // metres, > 0
  double grid_cell = 5e-4;          // hash cell of the GT lookup, metres, > 0
  Status Validate() const;
};

struct SlamErrorStats {
  std::size_t samples = 0;   // (point, frame) pairs
  double mean_mm = 0, median_mm = 0, p95_mm = 0;
};

struct SlamFrameError {
  int index = 0;
  std::size_t points_in_view = 0;
  double mean_mm = 0;        // over the frame's points in view; 0 when none
  double position_error_mm = -1;  // camera position error; -1 without GT pose
  std::size_t mosaic_points_in_view = 0;  // the same for the mosaic's points (every 16th)
  double mosaic_mean_mm = 0;
};

// Distance of each point to the nearest point of a dense reference surface (e.g. the mosaic's
// canonical points against gt/canonical_surface.ply, whose points are <= 0.2 mm apart). Points
// farther than `max_distance` (metres) from every surface point are counted as `beyond`, not in
// the statistics. Errors: empty surface, non-finite coordinates, max_distance <= 0.
struct SurfaceErrorStats {
  std::size_t points = 0;   // measured (within max_distance)
  std::size_t beyond = 0;   // farther than max_distance
  double mean_mm = 0, median_mm = 0, p95_mm = 0, rms_mm = 0;
};
NRSLAM_EXPORT Expected<SurfaceErrorStats> PointToSurfaceError(const std::vector<Eigen::Vector3f>& points,
                                                              const std::vector<Eigen::Vector3f>& surface,
                                                              double max_distance = 0.005);

class NRSLAM_EXPORT SlamEvaluator {
 public:
  static Expected<SlamEvaluator> Create(const CameraIntrinsics& camera, const SlamEvaluationOptions& o = {});
  SlamEvaluator(SlamEvaluator&&) noexcept;
  SlamEvaluator& operator=(SlamEvaluator&&) noexcept;
  ~SlamEvaluator();
  // Call after every StereoSlam::Process with the frame as read (gt_canonical, gt_depth,
  // gt_T_world_camera). Frames without GT are skipped (kFailedPrecondition only if no frame ever
  // had GT, from Summary()). Errors: GT maps of the wrong size or type.
  Expected<SlamFrameError> AddFrame(const StereoSlam& slam, const StereoSlamFrame& result, const io::Frame& gt);
  // Over all frames added: template-point error statistics (tracked frames only: lost frames are
  // counted in `lost_frames`, not in the error) and ATE.
  SlamErrorStats PointErrors() const;
  // The same error for the mosaic's points (every 16th point, registered in the frame that created
  // it through its projection there): the fused template of pipeline step 7.
  SlamErrorStats MosaicPointErrors() const;
  std::optional<double> AteMm() const;  // nullopt without GT poses
  int frames_with_gt() const;

  struct Impl;

 private:
  explicit SlamEvaluator(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam
