# Every examples/nrslam_*.cpp is one program of the same name (in <build>/bin).
file(GLOB NRSLAM_EXAMPLE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/nrslam_*.cpp)
foreach(src ${NRSLAM_EXAMPLE_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE nrslam::nrslam nrslam_warnings ${OpenCV_LIBS})
endforeach()
