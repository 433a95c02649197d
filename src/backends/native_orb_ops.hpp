// Internal: backend entry points of the native ORB front end (include/nrslam/features/native_orb.hpp).
// Host-side inputs and outputs on both backends; the CUDA versions keep their work buffers in a
// workspace owned by the NativeOrb object and the descriptors of each detected image on the
// device (DeviceDescriptors) for matching.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <vector>

#include "kernels/orb_kernels.hpp"
#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"

namespace nrslam {
struct NativeOrbMatches;       // nrslam/features/native_orb.hpp (not included: this header is also
struct NativeOrbMatchOptions;  // compiled by nvcc, which needs no OpenCV)
}  // namespace nrslam

namespace nrslam::backends::orb {

using kernels::orb::Keypoint;
using kernels::orb::Pyramid;
using kernels::orb::Test;
using Descriptor = std::array<std::uint32_t, kernels::orb::kWords>;

struct DetectArgs {
  const std::uint8_t* gray = nullptr;  // level 0, dense width x height
  const Pyramid* pyramid = nullptr;    // sizes, budgets and cells (BuildPyramid)
  int fast_threshold = 20;
  int max_features = 1500;
  const Test* tests = nullptr;         // kAngleBins x kBits rotated tests (host)
};

struct DetectResult {
  std::vector<Keypoint> keypoints;
  std::vector<Descriptor> descriptors;
  std::shared_ptr<const void> device;  // DeviceDescriptors (CUDA only)
};

// Descriptors of one detected image in device memory; `owner` is the workspace that made them.
struct DeviceDescriptors {
  std::shared_ptr<std::uint32_t> words;  // count x kWords, device memory (freed by its deleter)
  int count = 0;
  const void* owner = nullptr;
};

// Best and second-best distance of one query over all train descriptors; ties go to the lower
// train index. second = kNoSecond when there is one train.
struct BestMatch {
  int index = -1;
  int best = 0;
  int second = 0;
};
constexpr int kNoSecond = 1 << 20;

// The matching rule shared by NativeOrb::Match and FeatureMatcher's host path for 256-bit binary
// descriptors: Lowe's ratio test on ab[i] (best < ratio x second), the mutual check against ba
// (when o.mutual_check; ba must then hold nb entries), then the o.max_matches smallest distances
// (ties: lower index in A first). Options are not validated here.
NativeOrbMatches FilterBestMatches(const BestMatch* ab, int na, const BestMatch* ba, const NativeOrbMatchOptions& o);

// Workspace of one NativeOrb object on one backend (opaque; created on first use).
struct Workspace {
  virtual ~Workspace() = default;
};

namespace cpu {
Status Detect(const Context& ctx, const DetectArgs& args, std::unique_ptr<Workspace>* ws, DetectResult* out);
// Both directions: ab (na queries of A over B) and, when ba is not null, ba (nb queries of B over A).
Status Match(const Context& ctx, const Descriptor* a, int na, const Descriptor* b, int nb, BestMatch* ab,
             BestMatch* ba);
}  // namespace cpu

#if NRSLAM_WITH_CUDA
namespace cuda {
Status Detect(const Context& ctx, const DetectArgs& args, std::unique_ptr<Workspace>* ws, DetectResult* out);
// a, b: DeviceDescriptors made by this workspace.
Status Match(const Context& ctx, const DeviceDescriptors& a, const DeviceDescriptors& b, std::unique_ptr<Workspace>* ws,
             BestMatch* ab, BestMatch* ba);
}  // namespace cuda
#endif

}  // namespace nrslam::backends::orb
