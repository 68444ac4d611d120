<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rosmotor</name>
  <version>0.1.0</version>
  <description>
    Adaptive tracking of a 1-DoF mechanical system with friction, run as a ROS 2
    closed loop: plant, I&amp;I and sliding-mode observers, certainty-equivalent
    controller, lockstep sim clock and an MCAP recorder; reference loop, replay,
    comparison and the paper's figures.
  </description>
  <maintainer email="rosmotor@example.org">rosmotor maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- rosbags, mcap and mcap-ros2-support have no rosdep keys, and numba must be the pinned
       numba==0.68.1 (the compiled models): pip installs them (setup.py install_requires;
       README, "On a ROS 2 install"). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-scipy</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
