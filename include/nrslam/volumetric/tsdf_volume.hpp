// nrslam: the canonical TSDF volume of the volumetric fusion pipeline (seed 001; PIPELINES.md
// "Pipeline 2" steps 1, 7 and 8).
//
// A dense voxel grid over given bounds in the canonical frame (metres). Every voxel stores
//   D  truncated signed distance, normalised by the truncation distance (in [-1, 1]; > 0 in front of
//      the surface, i.e. on the camera side; < 0 behind it),
//   W  weight (0 = never observed), capped at max_weight,
//   C  colour (RGB, float 0..255),
//   named extra scalar channels (default: one, "temperature", deg C).
// Memory: (20 + 4 * channels) bytes per voxel, plus 24 bytes per voxel while a warp is used
// (canonical centres and their warped positions), all in the memory of the Context's backend: on
// CUDA the volume stays on the device and only the frame images go up, only meshes come down.
// Example: 100 x 80 x 40 mm at 1 mm = 320k voxels, 7.7 MB with one channel (15 MB with a warp).
//
// Integration (projective TSDF rule, KinectFusion style): each voxel centre x (canonical) is moved
// by the warp to S(x) (rigid when no warp is given), transformed into the camera, projected to the
// nearest pixel; with depth d there and the point's depth z, sdf = d - z. Only voxels in the ring
// |sdf| < truncation around the observed surface are updated (no free-space carving): with
// per-observation weight 1,
//   D <- (W D + sdf / trunc) / (W + 1),  C likewise,  W <- min(W + 1, max_weight);
//   every measured channel V <- (w V + v) / (w + 1) with w = min(W, channel_max_weight).
// The `thermal` image of a frame is the measurement of the channel named thermal_channel; a voxel
// observed for the first time in a frame that does not measure a channel gets that channel's
// initial value (temperature: the pouring temperature, so new surface starts hot).
// When to integrate (after K_min = 3 optimisation steps of the frame) is the caller's decision.
//
// Marching cubes over the cells whose 8 corners all have W >= the extraction's min_weight. The
// case table is generated from the cube's face rule "separate the inside corners" (consistent on
// shared faces, so the mesh is watertight where the volume is observed). Vertices share edges; their
// colour and channels are interpolated linearly along the edge (the restriction of the Kuhn
// tetrahedral interpolation to a cube edge); normals come from the interpolated central-difference
// gradient of D and point to the outside (+D).
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <opencv2/core/mat.hpp>
#include <string>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/triangle_mesh.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/export.hpp"
#include "nrslam/volumetric/space_warp.hpp"

namespace nrslam {

// Largest number of extra scalar channels per voxel.
inline constexpr int kMaxVolumeChannels = 8;

struct VolumeChannel {
  std::string name;                   // letters, digits, '_'; unique; not x y z nx ny nz red green blue alpha
  std::optional<float> initial_value; // given to newly observed voxels when the frame does not measure
                                      // the channel; unset = 0
};

struct NRSLAM_EXPORT TsdfVolumeOptions {
  // Edge of a voxel, metres. > 0. The seed uses 1-1.5 mm.
  double voxel_size = 0.0015;
  // Canonical position of the centre of voxel (0, 0, 0), metres; finite.
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  // Voxels along x, y, z; each >= 2.
  std::array<int, 3> dims = {64, 64, 64};
  // Truncation distance in voxels (trunc = truncation_voxels * voxel_size). >= 1.
  double truncation_voxels = 4.0;
  // Weight cap. > 0.
  float max_weight = 64.0f;
  // Weight cap of the channel averages, in (0, max_weight]: a measured channel value enters as
  //   V <- (w V + v) / (w + 1),  w = min(W, channel_max_weight),
  // an exponential moving average with memory ~channel_max_weight observations once W reaches it,
  // so a channel that changes with time at a fixed canonical point (temperature of cooling melt,
  // fresh melt over a mould surface seen cold before) follows within a few frames. Values above
  // max_weight act as max_weight.
  float channel_max_weight = 1.0f;
  // Extra scalar channels; at most kMaxVolumeChannels. Default: "temperature" starting at
  // DefaultPouringTemperatureC() (the seed's alloy + 250 K superheat).
  std::vector<VolumeChannel> channels;
  // The channel a frame's thermal image measures; "" = thermal images are ignored. Must name a
  // channel when not empty.
  std::string thermal_channel = "temperature";
  // Create() refuses volumes needing more than this (voxel data + warp buffers), bytes. > 0.
  std::size_t max_memory_bytes = std::size_t{4} << 30;

  TsdfVolumeOptions();

  // A grid covering the axis-aligned box [min, max] (metres) with the given voxel size.
  static TsdfVolumeOptions FromBounds(const Eigen::Vector3d& min, const Eigen::Vector3d& max,
                                      double voxel_size = 0.0015);

  // Names the first bad field, e.g. "TsdfVolumeOptions.voxel_size = -1: must be > 0".
  Status Validate() const;

  std::size_t num_voxels() const {
    return static_cast<std::size_t>(dims[0]) * static_cast<std::size_t>(dims[1]) * static_cast<std::size_t>(dims[2]);
  }
  double truncation() const { return truncation_voxels * voxel_size; }
  // Bytes of voxel data (without the warp buffers).
  std::size_t voxel_bytes() const { return num_voxels() * (20 + 4 * channels.size()); }
};

// One RGB-D (+ thermal) frame in a form the volume integrates.
struct RgbdObservation {
  cv::Mat depth;    // CV_32FC1 metres along the optical axis; 0 or non-finite = no depth. Required.
  cv::Mat color;    // CV_8UC3 BGR (OpenCV order), same size; empty = colour not updated
  cv::Mat thermal;  // CV_32FC1 deg C registered to depth, same size; empty or NaN = not measured
  CameraIntrinsics intrinsics;  // of the depth image (colour and thermal are registered to it)
  SE3 T_world_camera;           // camera -> world (the deformed space the warp maps into)
};

struct VolumeIntegrationStats {
  std::size_t voxels_updated = 0;  // voxels inside the truncation band of this frame
  std::size_t voxels_new = 0;      // of which observed for the first time
  BackendKind backend = BackendKind::kCpu;
};

struct NRSLAM_EXPORT MeshExtractionOptions {
  // Corners with a weight below this are unobserved for the mesh. > 0.
  float min_weight = 0.5f;
  // Drop vertices no triangle uses (possible at the border of the observed region).
  bool compact = true;
  Status Validate() const;
};

// A host copy of the voxel data (inspection, tests). Index i = x + nx (y + ny z).
struct VolumeHostCopy {
  std::array<int, 3> dims{};
  std::vector<float> tsdf;
  std::vector<float> weight;
  std::vector<Float3> color;                  // RGB 0..255
  std::vector<std::vector<float>> channels;   // [channel][voxel]
};

class NRSLAM_EXPORT TsdfVolume {
 public:
  // Allocates the volume on ctx's backend, every voxel D = 1, W = 0, C = 0, channels 0.
  // Errors: invalid options, the memory limit, allocation failure.
  static Expected<TsdfVolume> Create(const Context& ctx, const TsdfVolumeOptions& options = {});

  TsdfVolume(TsdfVolume&&) noexcept;
  TsdfVolume& operator=(TsdfVolume&&) noexcept;
  ~TsdfVolume();

  // Integrates a frame. `warp` maps canonical to deformed (world) space and must live on the same
  // backend; nullptr = identity (rigid fusion). Errors (nothing is changed): empty or wrongly typed
  // images, sizes that disagree with each other or with the intrinsics, bad intrinsics, a non-finite
  // pose, a warp on another backend or one that fails / returns the wrong number of points.
  Expected<VolumeIntegrationStats> Integrate(const RgbdObservation& frame, const SpaceWarp* warp = nullptr);

  // Marching cubes in the canonical frame; with `warp`, vertices and normals are then moved by it
  // (the deformed surface). Colours and every channel are vertex attributes ("temperature" ...).
  Expected<TriangleMesh> ExtractMesh(const MeshExtractionOptions& options = {}, const SpaceWarp* warp = nullptr) const;

  // Sets a channel from a model, on the host: for every voxel with W > 0 (or every voxel when
  // `observed_only` is false), value <- model(canonical centre, current value, weight). On CUDA the
  // channel makes one round trip to the host (not meant per frame). Unknown channel: kNotFound.
  Status SetChannelFromModel(const std::string& channel,
                             const std::function<float(const Eigen::Vector3f& centre, float value, float weight)>& model,
                             bool observed_only = true);
  // Sets a channel to `value` in every voxel with W > 0 (every voxel when `observed_only` is false);
  // runs on the backend. Unknown channel: kNotFound; non-finite value: kInvalidArgument.
  Status FillChannel(const std::string& channel, float value, bool observed_only = true);

  // Channel values at canonical points (host), by the linear shape functions of the Kuhn
  // tetrahedron containing each point; NaN where the point is outside the grid or a corner of its
  // cell is unobserved (W < min_weight). Unknown channel: kNotFound.
  Expected<std::vector<float>> SampleChannel(const std::string& channel, const std::vector<Eigen::Vector3f>& points,
                                             float min_weight = 0.5f) const;

  // D = 1, W = 0, colour and channels 0 everywhere.
  Status Reset();

  Expected<VolumeHostCopy> ToHost() const;

  const Context& context() const;
  const TsdfVolumeOptions& options() const;
  // Index of a channel, or -1.
  int channel_index(const std::string& name) const;
  // Canonical centre of voxel (x, y, z).
  Eigen::Vector3f VoxelCentre(int x, int y, int z) const;
  // Bytes this volume holds in the backend's memory now.
  std::size_t memory_bytes() const;

  // The voxel data in the backend's memory (index i = x + nx (y + ny z); channels channel-major:
  // value of channel c at voxel i is channels()[c * num_voxels + i]).
  const Buffer<float>& tsdf() const;
  const Buffer<float>& weight() const;
  const Buffer<Float3>& color() const;
  const Buffer<float>& channels() const;

  class Impl;

 private:
  TsdfVolume();
  std::unique_ptr<Impl> impl_;
};

}  // namespace nrslam
