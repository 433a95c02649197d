// nrslam: VolumetricFusion, the per-frame non-rigid RGB-D (+ thermal) fusion of pipeline 2
// (seed 001; PIPELINES.md "Pipeline 2"). It ties the existing pieces together; it owns no second
// copy of any of them:
//
//   TsdfVolume (canonical TSDF + colour + temperature)   GridDeformationField (S, a SpaceWarp)
//   ProjectiveIcp (rigid, first)                          DenseAssociation (dense terms)
//   KeyframeAnchors (sparse colour anchors, last K)       NonRigidSolver (GN/PCG or Ceres)
//   temperature.hpp (pouring temperature of new surface when there is no thermal image)
//
// Frames. The canonical frame is the world frame of the first frame (its camera pose is given at
// Create, identity by default). The field S maps canonical points to the *current camera frame*:
// its global motion (R, t) is the inverse camera pose T_camera_world (times the non-rigid node
// part). Per frame k > 0:
//   1. samples: the canonical marching-cubes vertices + normals of the model after frame k-1
//      (stride-subsampled to at most max_samples), warped by S (previous camera);
//   2. rigid projective ICP of the warped samples against the depth map -> dT (previous camera ->
//      current camera); S's global motion <- dT * (R, t);
//   3. `rounds` times: warp, DenseAssociation (distance / normal / view filters), anchors from the
//      last K keyframes (once per frame), NonRigidSolver::Solve over the field's nodes;
//   4. fusion through S (TsdfVolume::Integrate, ring of voxels |sdf| < truncation) only when the
//      solve made at least min_optimisation_steps Gauss-Newton / LM iterations this frame (the
//      seed's K_min = 3); rigid mode fuses after ICP;
//   5. marching cubes of the canonical model (next frame's samples), node insertion for the new
//      surface (the field's distance rule, new nodes extrapolated), and every keyframe_interval
//      frames a keyframe with its canonical map.
// Frame 0 is integrated through the rigid initial pose and creates the first nodes and keyframe.
//
// Temperature: the volume channel "temperature". With a thermal image it is fused like colour;
// without one, newly observed voxels take the model's pouring temperature (liquidus from the
// composition + superheat, temperature.hpp). The channel lives in canonical voxels, so it moves
// with the surface.
//
// Errors: bad options name the field; a bad frame is a typed error (FusionInputError, also
// named in the Status message) and changes nothing; a frame the tracker cannot use (ICP without
// enough pairs) is not an error: the result says so and the frame is not fused.
#pragma once

#include <Eigen/Core>
#include <memory>
#include <opencv2/core/mat.hpp>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/triangle_mesh.hpp"
#include "nrslam/export.hpp"
#include "nrslam/volumetric/dense_association.hpp"
#include "nrslam/volumetric/grid_deformation_field.hpp"
#include "nrslam/volumetric/keyframe_anchors.hpp"
#include "nrslam/volumetric/nonrigid_solver.hpp"
#include "nrslam/volumetric/projective_icp.hpp"
#include "nrslam/volumetric/temperature.hpp"
#include "nrslam/volumetric/tsdf_volume.hpp"

namespace nrslam {

struct NRSLAM_EXPORT VolumetricFusionOptions {
  // ---- volume ----
  double voxel_size = 0.0015;       // metres, > 0 (the seed: 1-1.5 mm)
  double truncation_voxels = 4;     // >= 1
  float max_weight = 64;            // > 0
  // Weight cap of the temperature average (TsdfVolumeOptions::channel_max_weight), > 0: the
  // temperature of a canonical point changes with time (cooling, fresh melt), so it is an
  // exponential moving average over about this many observations.
  float channel_max_weight = 1;
  // Bounds of the canonical volume. auto_bounds: the box of the first frame's valid points
  // (world frame, depth in [min_depth, max_depth]) grown by bounds_margin on every side; else
  // [bounds_min, bounds_max] (metres, min < max). The lattice of the field covers the same box.
  bool auto_bounds = true;
  double bounds_margin = 0.02;      // metres, >= 0
  Eigen::Vector3d bounds_min = Eigen::Vector3d::Constant(-0.5);
  Eigen::Vector3d bounds_max = Eigen::Vector3d::Constant(0.5);
  double min_depth = 0.05, max_depth = 3.0;  // metres; depth outside is ignored; 0 <= min < max
  std::size_t max_voxels = std::size_t{40} << 20;  // refuse larger grids (memory), >= 8
  float mesh_min_weight = 0.5f;     // marching cubes: corners observed at least this much, > 0

  // ---- deformation field ----
  double node_spacing_voxels = 4;   // lattice spacing = this * voxel_size (6 mm at 1.5 mm), > 0
  double insertion_distance_voxels = 2;  // the seed's pouring rate k, in voxels (3 mm), >= 0

  // ---- correspondences ----
  int max_samples = 60000;          // canonical mesh vertices used per frame (stride), >= 100
  ProjectiveIcpOptions icp;         // max_distance etc. in metres
  DenseAssociationOptions association;
  bool anchors = true;              // sparse colour anchors (needs colour images)
  KeyframeAnchorOptions keyframes;  // K = 5, 64 per pair
  int keyframe_interval = 5;        // a keyframe every this many frames (and frame 0), >= 1

  // ---- optimisation ----
  bool nonrigid = true;             // false: rigid fusion (ICP only, no node solve, no nodes)
  NonRigidSolverOptions solver;     // kAuto: Ceres on the CPU, GN/PCG on CUDA
  int rounds = 1;                   // associate + solve rounds per frame, >= 1
  int min_optimisation_steps = 3;   // K_min: fuse only after this many GN/LM iterations, >= 0

  // ---- temperature ----
  // true: a "temperature" channel: thermal images when the frames have them, else the pouring
  // temperature of `pouring` for new surface. false: no channel (and thermal images are ignored).
  bool temperature = true;
  PouringOptions pouring;

  // The defaults (1.5 mm voxels, Ceres on the CPU backend, GN/PCG on CUDA).
  static VolumetricFusionOptions Default();
  // Default() with every length that depends on the scene scale set from the voxel size:
  // ICP max_distance max(1 cm, 6 voxels) (4x that at the coarsest of 3 levels), association max_distance max(1 cm, 6 voxels),
  // max_depth_jump max(1 cm, 6 voxels), bounds_margin max(2 cm, 12 voxels).
  static VolumetricFusionOptions ForVoxelSize(double voxel_size);
  // Default() but GN/PCG on every backend, at most 30k samples, K = 3 keyframes: the preset
  // meant for the 2 s / frame CPU target.
  static VolumetricFusionOptions Fast();
  // Rigid fusion (nonrigid = false) with otherwise the same options as `base`.
  static VolumetricFusionOptions Rigid(const VolumetricFusionOptions& base = Default());

  // Names the first bad field (of this struct or a sub-struct).
  Status Validate() const;
  double node_spacing() const { return node_spacing_voxels * voxel_size; }
};

// One input frame. Images are registered to the depth camera.
struct FusionFrame {
  cv::Mat depth;    // CV_32FC1 metres along the optical axis; 0 / NaN = none. Required.
  cv::Mat color;    // CV_8UC3 BGR, same size, or empty
  cv::Mat thermal;  // CV_32FC1 deg C, same size, or empty
  double timestamp = 0;
  // When set, must equal the intrinsics the fusion was created with (kIntrinsicsMismatch).
  std::optional<CameraIntrinsics> intrinsics;
};

// Why a frame was refused (Process returns kInvalidArgument whose message starts with the name).
enum class FusionInputError {
  kNone,
  kEmptyDepth,           // no depth image
  kDepthType,            // depth not CV_32FC1
  kColorType,            // colour not CV_8UC3
  kThermalType,          // thermal not CV_32FC1
  kSizeMismatch,         // an image's size differs from the intrinsics' width x height
  kIntrinsicsMismatch,   // frame.intrinsics given and different from the fusion's
  kNoValidDepth,         // no pixel with finite depth in [min_depth, max_depth]
  kBadTimestamp,         // non-finite timestamp
};
NRSLAM_EXPORT std::string_view ToString(FusionInputError e);

struct FusionStageTime {
  // "mesh", "icp", "association", "anchors", "solve", "integrate", "insert_nodes", "keyframe"
  std::string stage;
  double ms = 0;
  BackendKind backend = BackendKind::kCpu;  // where the stage actually ran
};

struct FusionFrameResult {
  int index = 0;                 // 0-based count of accepted frames
  double timestamp = 0;
  bool fused = false;            // integrated into the volume
  std::string reason;            // why not fused / what was skipped; empty when all ran
  SE3 T_world_camera;            // estimated camera-to-world (world = canonical frame)
  bool icp_ran = false;
  IcpResult icp;                 // of this frame (icp.pose: previous camera -> current camera)
  DenseAssociationStats association;  // of the last round
  std::size_t anchors = 0;       // sparse anchors used
  bool solved = false;
  int optimisation_steps = 0;    // GN / LM iterations this frame (over the rounds)
  NonRigidReport solve;          // of the last round
  VolumeIntegrationStats integration;
  GridInsertStats inserted;
  int nodes = 0;                 // active field nodes after the frame
  std::size_t samples = 0;       // model samples used this frame
  std::size_t mesh_vertices = 0; // canonical mesh after the frame
  bool keyframe = false;
  std::vector<FusionStageTime> timings;
  double total_ms = 0;           // Process() wall time
};

class NRSLAM_EXPORT VolumetricFusion {
 public:
  // `intrinsics` of the depth camera; `T_world_camera0` the first frame's camera pose (the world
  // frame = canonical frame). Errors: invalid context, intrinsics, options.
  static Expected<VolumetricFusion> Create(const Context& ctx, const CameraIntrinsics& intrinsics,
                                           const VolumetricFusionOptions& options = VolumetricFusionOptions::Default(),
                                           const SE3& T_world_camera0 = SE3());
  VolumetricFusion(VolumetricFusion&&) noexcept;
  VolumetricFusion& operator=(VolumetricFusion&&) noexcept;
  ~VolumetricFusion();

  // The first problem of a frame for this fusion (kNone when it can be processed).
  FusionInputError CheckFrame(const FusionFrame& frame) const;
  // Processes one frame (see the header comment). Bad frames: kInvalidArgument, nothing changed.
  // Errors of the pieces (memory, CUDA) are passed on.
  Expected<FusionFrameResult> Process(const FusionFrame& frame);

  // Marching cubes of the canonical model (world frame of the first camera, metres), with colour
  // and "temperature" as vertex attributes. Empty before the first frame.
  Expected<TriangleMesh> CanonicalMesh() const;
  // The same mesh deformed to the last processed frame, in the world frame: T_world_camera * S(x)
  // (vertices and normals).
  Expected<TriangleMesh> DeformedMesh() const;
  // Deforms any canonical mesh to the last frame, world frame (e.g. CanonicalMesh()).
  Expected<TriangleMesh> Deform(const TriangleMesh& canonical) const;

  int frames_processed() const;
  bool initialised() const;       // the volume exists (after the first frame)
  const VolumetricFusionOptions& options() const;
  const CameraIntrinsics& intrinsics() const;
  const Context& context() const;
  // Valid once initialised().
  const TsdfVolume& volume() const;
  const GridDeformationField& field() const;
  SE3 T_world_camera() const;     // the last frame's estimated camera pose
  double pouring_temperature_c() const;  // initial value of new surface without thermal input

  struct Impl;

 private:
  VolumetricFusion();
  std::unique_ptr<Impl> impl_;
};

// ---- evaluation against a reference surface -------------------------------------------------

struct DistanceStats {
  std::size_t points = 0;   // within max_distance
  std::size_t beyond = 0;   // farther than max_distance (not in the statistics)
  double rms_mm = 0, mean_mm = 0, median_mm = 0, p90_mm = 0;
};

struct SurfaceComparison {
  // accuracy: mesh vertices -> nearest reference point; completeness: reference points -> the
  // mesh surface (its triangles sampled every sample_spacing).
  DistanceStats accuracy, completeness;
  double completeness_fraction = 0;  // reference points within completeness_tolerance of the mesh
  // Temperature at the mesh vertices (attribute "temperature") against the nearest reference
  // point's "temperature", over the accuracy pairs; NaN when either side has none.
  double temperature_mean_abs_c = 0, temperature_rms_c = 0, temperature_median_abs_c = 0, temperature_p90_abs_c = 0;
  double temperature_range_c = 0;    // max - min of the reference temperatures
  double temperature_error_pct = 0;  // mean |error| / range * 100
  bool has_temperature = false;
};

struct NRSLAM_EXPORT SurfaceComparisonOptions {
  double max_distance = 0.005;           // metres, > 0: pairs farther are "beyond"
  double sample_spacing = 0.0003;        // metres, > 0: triangle sampling for completeness
  double completeness_tolerance = 0.002; // metres, > 0
  Status Validate() const;
};

// Compares a mesh (e.g. VolumetricFusion::DeformedMesh) with a reference point set (e.g.
// gt/canonical_surface.ply, or another mesh's vertices). Errors: empty inputs, non-finite points.
NRSLAM_EXPORT Expected<SurfaceComparison> CompareSurfaces(const TriangleMesh& mesh, const PointCloud& reference,
                                                          const SurfaceComparisonOptions& options = {});

}  // namespace nrslam
