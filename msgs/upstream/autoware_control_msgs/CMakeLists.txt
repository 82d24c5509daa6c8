# Not upstream's build file: builds the verbatim msg/ files of autoware_control_msgs 1.12.0
# (see ../README.md) with rosidl, like msgs/CMakeLists.txt.
cmake_minimum_required(VERSION 3.21)
project(autoware_control_msgs)
set(UPSTREAM_DEPENDENCIES builtin_interfaces)
include(../rosidl_package.cmake)
