find_package(Catch2 2 REQUIRED)
include(Catch)

# Host tests: every tests/<module>/test_*.cpp, one executable, one CTest entry per test case.
file(GLOB_RECURSE NRSLAM_HOST_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*/test_*.cpp)
list(FILTER NRSLAM_HOST_TESTS EXCLUDE REGEX "/(cuda|consumer)/")
add_executable(nrslam_tests test_main.cpp ${NRSLAM_HOST_TESTS})
target_link_libraries(nrslam_tests PRIVATE nrslam::nrslam nrslam_test_support Catch2::Catch2 nrslam_warnings)
# White-box tests of internal modules (functions marked NRSLAM_EXPORT for this) include src/core paths.
target_include_directories(nrslam_tests PRIVATE ${PROJECT_SOURCE_DIR}/src/core ${PROJECT_SOURCE_DIR}/src)

add_library(nrslam_test_support STATIC support/test_support.cpp)
target_include_directories(nrslam_test_support PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(nrslam_test_support PUBLIC nrslam::nrslam Catch2::Catch2 ${OpenCV_LIBS})
target_compile_definitions(nrslam_test_support PUBLIC NRSLAM_DEFAULT_DATA_DIR="${NRSLAM_DATA_DIR}"
                                                      NRSLAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

set(_nrslam_test_env "NRSLAM_NUM_THREADS=2")
catch_discover_tests(nrslam_tests PROPERTIES ENVIRONMENT "${_nrslam_test_env}" TIMEOUT 600)

# CUDA tests: a separate executable that exits 77 (CTest "not run") when no GPU is visible.
if(NRSLAM_CUDA_ENABLED)
  file(GLOB_RECURSE NRSLAM_CUDA_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cuda/test_*.cpp)
  add_executable(nrslam_cuda_tests cuda/cuda_test_main.cpp ${NRSLAM_CUDA_TESTS})
  target_link_libraries(nrslam_cuda_tests PRIVATE nrslam::nrslam nrslam_test_support Catch2::Catch2 nrslam_warnings)
  target_include_directories(nrslam_cuda_tests PRIVATE ${PROJECT_SOURCE_DIR}/src/core ${PROJECT_SOURCE_DIR}/src
                                                       ${CMAKE_CURRENT_SOURCE_DIR})
  add_test(NAME nrslam_cuda_tests COMMAND nrslam_cuda_tests)
  set_tests_properties(nrslam_cuda_tests PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 900 ENVIRONMENT "${_nrslam_test_env}")
endif()

# Command-line contract of the main example program (options, output files and fields).
if(NRSLAM_BUILD_EXAMPLES)
  add_test(NAME nrslam_stereo_slam_cli
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/stereo_slam_cli.sh $<TARGET_FILE:nrslam_stereo_slam>)
  set_tests_properties(nrslam_stereo_slam_cli PROPERTIES ENVIRONMENT "${_nrslam_test_env}" TIMEOUT 600)
endif()

# Every public header compiles on its own with plain g++ (no CUDA, no TBB).
file(GLOB_RECURSE NRSLAM_PUBLIC_HEADERS RELATIVE ${PROJECT_SOURCE_DIR}/include CONFIGURE_DEPENDS
     ${PROJECT_SOURCE_DIR}/include/nrslam/*.hpp)
set(_hdr_sources "")
foreach(h ${NRSLAM_PUBLIC_HEADERS})
  string(MAKE_C_IDENTIFIER ${h} _id)
  set(_f ${CMAKE_CURRENT_BINARY_DIR}/header_check/${_id}.cpp)
  file(CONFIGURE OUTPUT ${_f} CONTENT "#include \"${h}\"\n")
  list(APPEND _hdr_sources ${_f})
endforeach()
add_library(nrslam_header_check OBJECT ${_hdr_sources})
target_include_directories(nrslam_header_check PRIVATE ${PROJECT_SOURCE_DIR}/include ${PROJECT_BINARY_DIR}/include)
target_link_libraries(nrslam_header_check PRIVATE Eigen3::Eigen opencv_core)
