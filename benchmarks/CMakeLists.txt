# nrslam_bench: the harness plus every benchmarks/suite_*.cpp (suites register themselves).
file(GLOB NRSLAM_BENCH_SUITES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/suite_*.cpp)
add_executable(nrslam_bench bench_main.cpp ${NRSLAM_BENCH_SUITES})
target_include_directories(nrslam_bench PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(nrslam_bench PRIVATE nrslam::nrslam nrslam_warnings ${OpenCV_LIBS} TBB::tbb)
target_compile_definitions(nrslam_bench PRIVATE NRSLAM_DEFAULT_DATA_DIR="${NRSLAM_DATA_DIR}")
