// nrslam: umbrella header. Includes the whole public API.
#pragma once

#include "nrslam/config.hpp"
#include "nrslam/core/backend.hpp"
#include "nrslam/core/buffer.hpp"
#include "nrslam/core/camera.hpp"
#include "nrslam/core/eigen_conversions.hpp"
#include "nrslam/core/image.hpp"
#include "nrslam/core/point_cloud.hpp"
#include "nrslam/core/se3.hpp"
#include "nrslam/core/status.hpp"
#include "nrslam/core/types.hpp"
#include "nrslam/core/version.hpp"
#include "nrslam/deformation/deformation_graph.hpp"
#include "nrslam/io/ply.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/io/trajectory.hpp"
#include "nrslam/io/visualize.hpp"
