add_executable(nrslam_info nrslam_info.cpp)
target_link_libraries(nrslam_info PRIVATE nrslam::nrslam nrslam_warnings)
add_executable(nrslam_seq nrslam_seq.cpp)
target_link_libraries(nrslam_seq PRIVATE nrslam::nrslam nrslam_warnings)
