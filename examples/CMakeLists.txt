add_executable(nrslam_info nrslam_info.cpp)
target_link_libraries(nrslam_info PRIVATE nrslam::nrslam nrslam_warnings)
add_executable(nrslam_sim nrslam_sim.cpp)
target_link_libraries(nrslam_sim PRIVATE nrslam::nrslam nrslam_warnings)
