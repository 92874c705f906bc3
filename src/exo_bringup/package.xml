<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>exo_bringup</name>
  <version>0.1.0</version>
  <description>System start-up (the exo command and launch files), MCAP recording and replay, analysis, experiments and the operator console.</description>
  <maintainer email="exo-maintainers@example.org">Exoskeleton stack maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>python3-setuptools</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>exo_msgs</exec_depend>
  <exec_depend>exo_planning</exec_depend>
  <exec_depend>exo_control</exec_depend>
  <exec_depend>exo_sim</exec_depend>
  <exec_depend>exo_hw_bridge</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- websockets.asyncio.server needs websockets 13; apt's is older, the pip pin supplies it -->
  <exec_depend version_gte="13.0">python3-websockets</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- exec_depend without a rosdep key (none in rosdistro; pip, requirements/base.txt): mcap mcap-ros2-support lz4 zstandard -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>builtin_interfaces</test_depend>
  <!-- test_depend without a rosdep key (none in rosdistro; pip, requirements/base.txt): rosbags playwright -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
