<?xml version="1.0"?>
<!-- Written for this vendored copy: the message definitions in this folder are
     trajectory_msgs 1.13.1 from Debian's ros-trajectory-msgs package (https://github.com/ros/common_msgs), unchanged; see LICENSE. -->
<package format="2">
  <name>trajectory_msgs</name>
  <version>1.13.1</version>
  <description>Trajectory messages: JointTrajectory, JointTrajectoryPoint (vendored message definitions, unchanged).</description>
  <maintainer email="none@example.invalid">motion-switching (vendored copy)</maintainer>
  <license>BSD</license>
  <url type="repository">https://github.com/ros/common_msgs</url>
</package>
