# Builds the upstream interface package of the including CMakeLists.txt
# (project name = package name) from its verbatim msg/*.msg files, for
# rclpy against the ROS 2 wheels (launch_scripts/setup_python.sh) or in a
# colcon workspace. UPSTREAM_DEPENDENCIES: the interface packages its
# messages use.
if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
foreach(_dep IN LISTS UPSTREAM_DEPENDENCIES)
  find_package(${_dep} REQUIRED)
endforeach()
include(${CMAKE_CURRENT_LIST_DIR}/../cmake/wheel_include_dirs.cmake)

file(GLOB _msgs RELATIVE "${CMAKE_CURRENT_SOURCE_DIR}" CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/msg/*.msg")
list(SORT _msgs)
rosidl_generate_interfaces(${PROJECT_NAME} ${_msgs} DEPENDENCIES ${UPSTREAM_DEPENDENCIES})

ament_export_dependencies(rosidl_default_runtime)
ament_package()
