<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lfl_nodes</name>
  <version>0.1.0</version>
  <description>Learning from a Learner: ROS-free core (grid world, soft MDP, Algorithm 1) and rclpy nodes.</description>
  <maintainer email="lfl@example.com">lfl</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>lfl_msgs</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
