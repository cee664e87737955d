<?xml version="1.0"?>
<!-- Written for this vendored copy: the message definitions in this folder are
     std_msgs 0.5.13 from Debian's ros-std-msgs package (https://github.com/ros/std_msgs), unchanged; see LICENSE. -->
<package format="2">
  <name>std_msgs</name>
  <version>0.5.13</version>
  <description>Standard ROS messages: Header (vendored message definitions, unchanged).</description>
  <maintainer email="none@example.invalid">motion-switching (vendored copy)</maintainer>
  <license>BSD</license>
  <url type="repository">https://github.com/ros/std_msgs</url>
</package>
