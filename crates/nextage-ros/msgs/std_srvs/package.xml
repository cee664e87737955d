<?xml version="1.0"?>
<!-- Written for this vendored copy: the message definitions in this folder are
     std_srvs 1.11.3 from Debian's ros-std-srvs package (https://github.com/ros/ros_comm_msgs), unchanged; see LICENSE. -->
<package format="2">
  <name>std_srvs</name>
  <version>1.11.3</version>
  <description>Standard services: Empty (vendored message definitions, unchanged).</description>
  <maintainer email="none@example.invalid">motion-switching (vendored copy)</maintainer>
  <license>BSD</license>
  <url type="repository">https://github.com/ros/ros_comm_msgs</url>
</package>
