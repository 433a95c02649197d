add_executable(nrslam_info nrslam_info.cpp)
target_link_libraries(nrslam_info PRIVATE nrslam::nrslam nrslam_warnings)
add_executable(nrslam_match_eval nrslam_match_eval.cpp)
target_link_libraries(nrslam_match_eval PRIVATE nrslam::nrslam nrslam_warnings ${OpenCV_LIBS})
