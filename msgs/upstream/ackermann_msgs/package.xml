<?xml version="1.0"?>
<package format="3">
  <name>ackermann_msgs</name>
  <version>2.0.2</version>
  <description>Message definitions of upstream ackermann_msgs 2.0.2 (verbatim msg/ files), built for the lkmrl tests; not the upstream package.xml.</description>
  <maintainer email="dev@lkmrl.invalid">LK-MRL developers</maintainer>
  <license>BSD</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
