<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mems_ilc_ros</name>
  <version>0.1.0</version>
  <description>Vision-based iterative learning control of MEMS micropositioning stages: simulated
    stage/DAQ, camera pattern matching at 10 Hz, Kalman intersample estimation with adaptive gain
    correction, and P-type ILC, as a ROS 2 node graph.</description>
  <maintainer email="maintainers@mems-ilc-ros.org">mems_ilc_ros maintainers</maintainer>
  <license file="LICENSE">Apache-2.0</license>

  <!-- Every key below is what the code imports (test/test_package_xml.py checks both ways).
       Python keys as named in rosdistro's rosdep/python.yaml; "-pip" keys install from PyPI. -->

  <!-- ROS 2 messages, services and client library -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/experiment.launch.xml: `ros2 launch`, its XML front end, launch_ros's node tags -->
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>launch_xml</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Python -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>     <!-- report -->
  <exec_depend>python3-psutil</exec_depend>         <!-- soak: memory of the run -->
  <exec_depend>python3-rosbags-pip</exec_depend>    <!-- trial_recorder, report -->
  <exec_depend>python3-ruamel.yaml</exec_depend>    <!-- bag_yaml: the YAML errors rosbags catches -->
  <exec_depend>python3-filterpy-pip</exec_depend>   <!-- bench: the filterpy baseline -->
  <!-- recording.py reads bags with mcap; rosdep has no key for mcap alone, and the pip package of
       mcap-ros2-support requires it (the tests use mcap_ros2 too) -->
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- live.py (the live view of mems-ilc run) imports foxglove from the pip package foxglove-sdk; rosdistro has
       no key for it (only for the foxglove_bridge and foxglove_msgs ROS packages): pip install -r
       requirements.txt installs it, pinned -->

  <test_depend>lifecycle_msgs</test_depend>         <!-- test_stage_driver: a lifecycle services client -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-xdist</test_depend>   <!-- make test: pytest -n 2 -->
  <test_depend>python3-colcon-common-extensions</test_depend>  <!-- test_colcon_layout builds with colcon -->
  <test_depend>python3-catkin-pkg</test_depend>     <!-- test_package_xml parses this file -->
  <test_depend>python3-websockets</test_depend>     <!-- test_live: a Foxglove protocol client -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
