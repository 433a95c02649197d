// Internal: the marching-cubes case table, generated on first use (host).
#pragma once

#include "kernels/tsdf_kernels.hpp"

namespace nrslam::kernels {

// Built from the face rule "each maximal run of inside corners (D < 0) on a face is cut off by one
// segment"; segments oriented counter-clockwise seen from outside the cube are chained into loops
// and fan-triangulated, so triangles wind counter-clockwise seen from the outside (+D) side.
const McTable& MarchingCubesTable();

}  // namespace nrslam::kernels
