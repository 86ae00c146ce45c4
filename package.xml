<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pointdifformer_ros</name>
  <version>0.1.0</version>
  <description>LiDAR odometry with PointDifformer (graph neural PDE features, heat-kernel-signature attention, weighted SVD): ROS 2 node, bag replay evaluation, dataset converters, LiDAR simulator, training and export tools.</description>
  <maintainer email="maintainers@pointdifformer-ros.invalid">pointdifformer_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Build type ament_python (see <export>): it needs no buildtool_depend. Every key below resolves
       for Humble, Jazzy and Kilted (test/test_package_xml.py). torch and torchdiffeq have no usable key
       (Ubuntu's python3-torch is too old for the model file): README, "In a ROS 2 workspace". -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>diagnostic_updater</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
