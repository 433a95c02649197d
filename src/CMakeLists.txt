include(GenerateExportHeader)

# Every module adds its files under these folders; no list to edit.
file(GLOB_RECURSE NRSLAM_CORE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/core/*.cpp)
file(GLOB_RECURSE NRSLAM_CPU_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/backends/cpu/*.cpp)
file(GLOB_RECURSE NRSLAM_CUDA_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/backends/cuda/*.cu)

add_library(nrslam SHARED ${NRSLAM_CORE_SOURCES} ${NRSLAM_CPU_SOURCES})
add_library(nrslam::nrslam ALIAS nrslam)
if(NRSLAM_CUDA_ENABLED)
  target_sources(nrslam PRIVATE ${NRSLAM_CUDA_SOURCES})
  set_target_properties(nrslam PROPERTIES CUDA_SEPARABLE_COMPILATION OFF CUDA_RUNTIME_LIBRARY Static)
  target_compile_options(nrslam PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -lineinfo>)
  target_compile_definitions(nrslam PRIVATE CUB_WRAPPED_NAMESPACE=nrslam_cub)
  target_link_libraries(nrslam PRIVATE CUDA::cudart_static)
endif()

configure_file(${PROJECT_SOURCE_DIR}/cmake/config.hpp.in ${PROJECT_BINARY_DIR}/include/nrslam/config.hpp @ONLY)
generate_export_header(nrslam BASE_NAME NRSLAM EXPORT_FILE_NAME ${PROJECT_BINARY_DIR}/include/nrslam/export.hpp)

target_compile_features(nrslam PUBLIC cxx_std_20)
target_include_directories(nrslam
  PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/include> $<BUILD_INTERFACE:${PROJECT_BINARY_DIR}/include>
         $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/core ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(nrslam
  PUBLIC Eigen3::Eigen opencv_core
  PRIVATE TBB::tbb Ceres::ceres opencv_imgproc opencv_imgcodecs opencv_features2d opencv_calib3d $<$<BOOL:${NRSLAM_WITH_VIDEOIO}>:opencv_videoio>
          $<BUILD_INTERFACE:nrslam_warnings>)
set_target_properties(nrslam PROPERTIES
  CXX_VISIBILITY_PRESET hidden CUDA_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON
  VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}
  POSITION_INDEPENDENT_CODE ON)
