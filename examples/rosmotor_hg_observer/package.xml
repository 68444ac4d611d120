<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rosmotor_hg_observer</name>
  <version>0.1.0</version>
  <description>A high-gain velocity observer with fixed nominal friction, as a rosmotor plugin.</description>
  <maintainer email="rosmotor@example.org">rosmotor maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rosmotor</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
