// Main of nrslam_cuda_tests: exits 77 (CTest "not run") when no CUDA device is visible, so a
// machine without a GPU reports these tests as skipped, never as passed or failed.
#define CATCH_CONFIG_RUNNER
#include <catch2/catch.hpp>
#include <cstdio>

#include "nrslam/nrslam.hpp"

int main(int argc, char** argv) {
  std::string why;
  const auto devices = nrslam::ListCudaDevices(&why);
  if (devices.empty()) {
    std::printf("nrslam_cuda_tests: SKIPPED, %s\n", why.c_str());
    return 77;
  }
  std::printf("nrslam_cuda_tests on %s (compute %d.%d)\n", devices[0].name.c_str(), devices[0].compute_major,
              devices[0].compute_minor);
  return Catch::Session().run(argc, argv);
}
