// nrslam: shared pieces of the synthetic scene renderers (camera trajectories, frame statistics).
#pragma once

#include <string_view>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam::sim {

// How the (left) camera moves over the surface.
enum class Trajectory {
  kScan,   // sweeps back and forth along the surface at constant speed (plus a slow lateral weave)
  kHover,  // stays above the surface centre with a small hand tremor
  kOrbit,  // circles the surface centre at constant speed, always looking at the centre
};
NRSLAM_EXPORT std::string_view ToString(Trajectory t);
NRSLAM_EXPORT Expected<Trajectory> ParseTrajectory(std::string_view text);

// What a render produced, for checking difficulty floors.
struct RenderStats {
  double valid_fraction = 0;      // pixels of the left/colour image that see the surface
  double highlight_fraction = 0;  // pixels of the left/colour image whose specular term adds >= 40 grey levels
  double mean_grey = 0;           // mean grey level of the left/colour image over all pixels
};

}  // namespace nrslam::sim
