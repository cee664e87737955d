<?xml version="1.0"?>
<!-- The project's own service definitions (MIT OR Apache-2.0, as the project). -->
<package format="2">
  <name>motion_switching_msgs</name>
  <version>0.1.0</version>
  <description>motion-switching's own services: a JSON request and reply, for a simulator's control channel (reset, snapshot, slip) beside the robot's standard topics.</description>
  <maintainer email="none@example.invalid">motion-switching</maintainer>
  <license>MIT OR Apache-2.0</license>
</package>
