add_executable(nrslam_info nrslam_info.cpp)
target_link_libraries(nrslam_info PRIVATE nrslam::nrslam nrslam_warnings)
