<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hsm_ros</name>
  <version>0.1.0</version>
  <description>Anytime stereo depth: Hierarchical Stereo Matching (HSM, CVPR 2019) publishing disparity coarse to fine, one topic per stage, within a latency deadline.</description>
  <maintainer email="hsm-ros-maintainers@googlegroups.com">hsm_ros developers</maintainer>
  <license file="LICENSE">MIT</license>

  <!-- ROS: the node, its messages, launch/hsm.launch.py -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>stereo_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>  <!-- regions: geometry_msgs/PolygonStamped -->
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>  <!-- hsm_lifecycle_node (rclpy.lifecycle) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- Not declared: stereo_image_proc, used only by hsm.launch.py point_cloud:=true (off by default). -->

  <!-- Python -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-skimage</exec_depend>
  <!-- pip: rosbags -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- pip: mcap-ros2-support, which brings mcap (rosdep has no key for mcap alone) -->
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- training data only (hsm_ros.mesh_world): trimesh, and embreex from pip (x86_64 wheels) -->
  <exec_depend>python3-trimesh</exec_depend>
  <!-- backend onnxruntime (the runtime extra); protobuf reads the stage graphs' metadata (with onnx) -->
  <exec_depend>python3-onnxruntime-pip</exec_depend>
  <exec_depend>python3-protobuf</exec_depend>
  <!-- Optional features without a rosdep key, from pip through setup.py's extras:
       pip: onnx and pip: onnxscript (hsm_export, the export extra; onnx reads the graphs for the runtime extra too),
       pip: openvino (backend openvino, the openvino extra), pip: ray (hsm_process on Ray, the cluster extra),
       pip: foxglove-sdk (hsm_view, with the ros extra) -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-yaml</test_depend>
  <test_depend>python3-setuptools</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
