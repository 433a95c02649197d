#include <catch2/catch.hpp>

#include "nrslam/sim/tissue_scene.hpp"
#include "support/test_support.hpp"

TEST_CASE("placeholder sim", "[sim]") { SUCCEED(); }
