cmake_minimum_required(VERSION 3.21)
project(lkmrl_msgs)

# ROS 2 defaults: C++17, warnings on.
if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

include(cmake/wheel_include_dirs.cmake)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Observation.msg"
  "msg/PedestrianBelief.msg"
  "msg/ControlCommand.msg"
  "msg/EpisodeStatus.msg"
  "msg/Occluder.msg"
  "msg/ScenePedestrian.msg"
  "msg/Scene.msg"
  "msg/TrackBelief.msg"
  "msg/PedestrianBeliefArray.msg"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
