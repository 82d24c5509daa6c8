# Not upstream's build file: builds the verbatim msg/ files of vision_msgs 4.1.1
# (see ../README.md) with rosidl, like msgs/CMakeLists.txt.
cmake_minimum_required(VERSION 3.21)
project(vision_msgs)
set(UPSTREAM_DEPENDENCIES std_msgs geometry_msgs)
include(../rosidl_package.cmake)
