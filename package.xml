<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cpi2_ros</name>
  <version>0.1.0</version>
  <description>C-PI²: learning variable-impedance skills (trajectory + full coupled stiffness) by policy search, on a ROS 2 graph</description>
  <maintainer email="cpi2_ros@example.com">cpi2_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 packages (rosdep resolves these from the ROS distribution). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- Needed only by launch/cpi2.launch.py (ros2 launch cpi2_ros cpi2.launch.py);
       ament_index_python is what the launch file uses for get_package_share_directory. -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <!-- System Python dependencies (rosdep keys from rosdistro's rosdep/python.yaml). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- mcap / mcap-ros2-support (bag I/O) have no rosdep key; they come from
       setup.py's install_requires (pip). numba and isal (the chunks' CRC-32) are optional
       speed-ups (extra "fast"). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
