// Stand-in for the CMake-generated config header, for the stand-alone refine harness only.
#pragma once
#define NRSLAM_WITH_CUDA 1
#define NRSLAM_WITH_VIDEOIO 0
