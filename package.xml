<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>improper_mixer</name>
  <version>0.1.0</version>
  <description>
    Learns online the best improper mixture of base controllers (softmax policy gradient,
    GradEst/SPGE, score-function and projection-free estimators), with a mixer node that forwards
    the sampled controller's command every tick, simulator nodes for the cartpole and the queueing
    networks of the paper, MCAP recording and replay.
  </description>
  <maintainer email="dev@improper-mixer.invalid">improper_mixer developers</maintainer>
  <license>Apache-2.0</license>

  <!-- what the code imports (improper_mixer/, sim_nodes/, launch/) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rosidl_parser</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the launch files (launch/*.launch.py) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- MCAP bags (improper_mixer/bag): the mcap Python library -->
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- optional: python3-numba compiles the offline rollouts' tick loops (numpy runs them otherwise) -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
