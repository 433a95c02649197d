// nrslam: writing synthetic scenes as sequences in the nrslam format (io::SequenceWriter), with
// gt/ (depth, canonical coordinates, poses, canonical_surface.ply; casting: temperature).
#pragma once

#include <functional>
#include <string>

#include "nrslam/core/backend.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"
#include "nrslam/sim/casting_scene.hpp"
#include "nrslam/sim/tissue_scene.hpp"

namespace nrslam::sim {

// Called after each written frame with (frames done, frames in all).
using ProgressFn = std::function<void(int, int)>;

struct GenerateSummary {
  int frames = 0;
  std::size_t surface_points = 0;      // points in gt/canonical_surface.ply
  double mean_highlight_fraction = 0;  // over the frames
  double mean_valid_fraction = 0;
  double render_seconds = 0;           // rendering only
  double total_seconds = 0;            // rendering and writing
};

// Renders frames 0 .. frames-1 (frames >= 1) into `dir` (created; a folder that already holds a
// sequence is refused by io::SequenceWriter). Errors name the frame and what failed.
NRSLAM_EXPORT Expected<GenerateSummary> GenerateTissueSequence(const Context& ctx, const TissueSceneOptions& options,
                                                               int frames, const std::string& dir,
                                                               const ProgressFn& progress = {});
NRSLAM_EXPORT Expected<GenerateSummary> GenerateCastingSequence(const Context& ctx, const CastingSceneOptions& options,
                                                                int frames, const std::string& dir,
                                                                const ProgressFn& progress = {});

}  // namespace nrslam::sim
