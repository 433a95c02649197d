// Stand-in for the CMake-generated export header, for the stand-alone refine harness only.
#pragma once
#define NRSLAM_EXPORT
#define NRSLAM_NO_EXPORT
