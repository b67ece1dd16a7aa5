<?xml version="1.0"?>
<package format="2">
  <name>sensor_msgs</name>
  <version>1.13.1</version>
  <description>ROS 1 message definitions of sensor_msgs, as Debian's ros-sensor-msgs package ships them (BSD-3-clause).</description>
  <maintainer email="vlink@localhost">vlink</maintainer>
  <license>BSD</license>
  <buildtool_depend>catkin</buildtool_depend>
</package>
