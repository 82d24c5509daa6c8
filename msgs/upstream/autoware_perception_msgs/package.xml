<?xml version="1.0"?>
<package format="3">
  <name>autoware_perception_msgs</name>
  <version>1.12.0</version>
  <description>Message definitions of upstream autoware_perception_msgs 1.12.0 (verbatim msg/ files), built for the lkmrl tests; not the upstream package.xml.</description>
  <maintainer email="dev@lkmrl.invalid">LK-MRL developers</maintainer>
  <license>Apache License 2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <depend>unique_identifier_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
