include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

install(TARGETS nrslam EXPORT nrslamTargets
        LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
        RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR}
        INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(DIRECTORY ${PROJECT_SOURCE_DIR}/include/nrslam DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES ${PROJECT_BINARY_DIR}/include/nrslam/config.hpp ${PROJECT_BINARY_DIR}/include/nrslam/export.hpp
        DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/nrslam)
install(EXPORT nrslamTargets NAMESPACE nrslam:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nrslam)
if(TARGET nrslam_info)
  install(TARGETS nrslam_info RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
endif()

configure_package_config_file(${PROJECT_SOURCE_DIR}/cmake/nrslamConfig.cmake.in
  ${PROJECT_BINARY_DIR}/nrslamConfig.cmake INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nrslam)
write_basic_package_version_file(${PROJECT_BINARY_DIR}/nrslamConfigVersion.cmake
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMajorVersion)
install(FILES ${PROJECT_BINARY_DIR}/nrslamConfig.cmake ${PROJECT_BINARY_DIR}/nrslamConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nrslam)
