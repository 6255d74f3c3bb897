<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>nmr_formation</name>
  <version>0.1.0</version>
  <description>Leader-follower formation control of unicycle (nonholonomic) mobile robots with integral
    sliding-mode control and high-gain-observer output feedback (after Yousuf, Robotica 2019).</description>
  <maintainer email="dev@nmr-formation.invalid">nmr_formation developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Runtime dependencies under their rosdep keys: the same set as pyproject.toml's [project] dependencies
       (there as PyPI wheels: ros-jazzy-rclpy[fastrtps] and ros-jazzy-common-interfaces carry the ROS ones). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- the orchestrator's default transport is a Fast DDS profile (nmr_formation/fastdds_loopback.xml) -->
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-jinja2</exec_depend>
  <!-- the shipped launch files (share/nmr_formation/launch/*.launch.xml): `ros2 launch`, its XML frontend and
       the <node> action; not on PyPI, and not needed by `nmr-formation run`, which starts the nodes itself -->
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>launch_xml</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- mcap (PyPI mcap; the rosbag2 MCAP writer/reader of nmr_formation/bag.py, pulls zstandard and lz4) has
       no rosdep key in rosdistro's rosdep/python.yaml: install it with pip into the Python environment that
       runs the nodes, e.g. pip install "mcap>=1.6,<2". -->

  <test_depend>python3-pytest</test_depend>
  <!-- The tests also need rosbags and mcap_ros2 (PyPI rosbags, mcap-ros2-support: independent MCAP readers
       to check bag.py against) and colcon; pip install ".[test]" installs them (pyproject.toml). -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
