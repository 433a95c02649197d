// nrslam: plain element types shared by host code, Buffers and device kernels.
//
// These are trivially copyable PODs (no Eigen here: this header is also compiled into CUDA code), so
// they can live in a Buffer on any backend and be read by kernels. Eigen conversions are in
// nrslam/core/eigen_conversions.hpp.
#pragma once

#include <cstdint>
#include <type_traits>

namespace nrslam {

struct Float3 {
  float x = 0, y = 0, z = 0;
};
static_assert(sizeof(Float3) == 12 && std::is_trivially_copyable_v<Float3>);


// A rigid transform as a unit dual quaternion q = r + eps d, stored Hamilton-style as
// r = (w, x, y, z), d = (w, x, y, z). It maps x to R x + t with r = q(R), d = 1/2 (0, t) r.
struct DualQuaternion {
  float real[4] = {1, 0, 0, 0};
  float dual[4] = {0, 0, 0, 0};

  static DualQuaternion Identity() { return {}; }
};
static_assert(sizeof(DualQuaternion) == 32 && std::is_trivially_copyable_v<DualQuaternion>);

// An RGB colour, 8 bits per channel.
struct Rgb8 {
  std::uint8_t r = 0, g = 0, b = 0;
};
static_assert(sizeof(Rgb8) == 3);

}  // namespace nrslam
