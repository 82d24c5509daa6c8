# Not upstream's build file: builds the verbatim msg/ files of autoware_perception_msgs 1.12.0
# (see ../README.md) with rosidl, like msgs/CMakeLists.txt.
cmake_minimum_required(VERSION 3.21)
project(autoware_perception_msgs)
set(UPSTREAM_DEPENDENCIES builtin_interfaces geometry_msgs std_msgs unique_identifier_msgs)
include(../rosidl_package.cmake)
