# A downstream project: plain C++ (no CUDA language), nrslam found through its package config.
cmake_minimum_required(VERSION 3.24)
project(nrslam_consumer LANGUAGES CXX)
find_package(nrslam 0.1 REQUIRED)
add_executable(nrslam_consumer main.cpp)
target_link_libraries(nrslam_consumer PRIVATE nrslam::nrslam)
