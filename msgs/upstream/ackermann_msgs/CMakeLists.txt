# Not upstream's build file: builds the verbatim msg/ files of ackermann_msgs 2.0.2
# (see ../README.md) with rosidl, like msgs/CMakeLists.txt.
cmake_minimum_required(VERSION 3.21)
project(ackermann_msgs)
set(UPSTREAM_DEPENDENCIES std_msgs)
include(../rosidl_package.cmake)
