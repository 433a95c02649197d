// Test helpers shared by the host and CUDA test executables.
#pragma once

#include <Eigen/Core>
#include <cstdlib>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "nrslam/nrslam.hpp"

namespace nrslam::test {

// Sets (value != nullptr) or clears an environment variable for its lifetime, restores it after.
class ScopedEnv {
 public:
  ScopedEnv(const char* name, const char* value) : name_(name) {
    if (const char* old = std::getenv(name)) old_ = old;
    if (value)
      setenv(name, value, 1);
    else
      unsetenv(name);
  }
  ~ScopedEnv() {
    if (old_)
      setenv(name_, old_->c_str(), 1);
    else
      unsetenv(name_);
  }
  ScopedEnv(const ScopedEnv&) = delete;
  ScopedEnv& operator=(const ScopedEnv&) = delete;

 private:
  const char* name_;
  std::optional<std::string> old_;
};

// NRSLAM_DATA_DIR (environment) or the configured default; nullopt when the folder is absent.
std::optional<std::string> DataDir();
// A subfolder of the data dir; nullopt (and a WARN naming what is skipped) when absent.
std::optional<std::string> DataPath(const std::string& relative, const std::string& skipping);

// A CPU context with 2 threads (CI has 2 cores).
Context CpuContext();
// A CUDA context; only call in nrslam_cuda_tests (which exits 77 when no device is visible).
Context CudaContext();

// Points on a smooth bumpy sheet z = z0 + a sin(x/l) cos(y/l) over [0,wx] x [0,wy], jittered.
std::vector<Eigen::Vector3f> SheetPoints(std::size_t n, float wx, float wy, std::uint64_t seed,
                                         std::vector<Eigen::Vector3f>* normals = nullptr);

// Rendered frames [first, last] of the casting scene at width x height (focal_px), the canonical
// surface those frames saw and its bounding box: the case of the fusion tests on both backends.
struct CastingCase {
  CameraIntrinsics intrinsics;
  std::vector<io::Frame> frames;
  PointCloud gt;
  Eigen::Vector3f lo = Eigen::Vector3f::Zero(), hi = Eigen::Vector3f::Zero();  // of gt (zero when empty)
};
CastingCase RenderCasting(const Context& ctx, int width, int height, double focal_px, int first, int last);

// The fusion input of a rendered frame: depth, colour, thermal and timestamp.
FusionFrame ToFusionFrame(const io::Frame& f);

// The relocalisation case of the StereoSlam tests on both backends: a close camera (40 mm, 400 px
// focal length at 320 x 240: a view of about 32 x 24 mm) on the renderer's stadium scan (two 30 mm
// straight passes joined by 5 mm half circles, 91.4 mm per loop) at 1.2 mm per frame, no
// breathing. Frame 25 is at the far end of the first pass, 30 mm from frame 0; frame 73 is on the
// closing half circle about 3 mm from frame 0; frames 25 and 73 share a strip of at most a few mm.
sim::TissueSceneOptions RelocalisationScan();
// StereoSlamOptions::Default() for it: template stride and cell 6 px, no mosaic.
StereoSlamOptions RelocalisationOptions(int keyframes);

}  // namespace nrslam::test
