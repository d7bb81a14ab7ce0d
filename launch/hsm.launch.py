"""Launch hsm_node on one stereo camera, optionally with stereo_image_proc's point cloud.

    ros2 launch hsm_ros hsm.launch.py namespace:=stereo deadline_ms:=150 point_cloud:=true

Launch arguments (default in brackets):
  namespace               namespace of the node(s); every topic below is relative to it [""]
  params_file             parameter file [the installed share/hsm_ros/config/hsm.yaml]
  weights                 checkpoint file; empty = the weights shipped with hsm_ros [""]
  deadline_ms             latency budget per frame in ms; 0 = no deadline [0.0]
  image_transport         how the images arrive: raw or compressed [raw]
  left_image              left rectified image topic [left/image_rect]
  right_image             right rectified image topic [right/image_rect]
  left_info               left camera_info topic [left/camera_info]
  right_info              right camera_info topic [right/camera_info]
  lifecycle               start the managed hsm_lifecycle_node instead of hsm_node [false]
  point_cloud             also start stereo_image_proc's point_cloud_node on the disparity [false]
  point_cloud_queue_size  point_cloud_node's queue_size [30]

weights, deadline_ms and image_transport are applied after params_file, so they override it.
Under a namespace a parameter file applies only where it is keyed `/**:` (or with the node's full
name): a file keyed `hsm_node:` is then ignored.

point_cloud:=true needs stereo_image_proc (image_pipeline), which hsm_ros does not depend on;
install it with e.g. `apt install ros-$ROS_DISTRO-stereo-image-proc`. Its cloud goes to points2,
the topic hsm_node itself publishes with publish_points: true, so enable one of the two.
"""

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("namespace", default_value="",
                              description="Namespace of the node(s); the topics are relative to it."),
        DeclareLaunchArgument("params_file",
                              default_value=PathJoinSubstitution([FindPackageShare("hsm_ros"), "config", "hsm.yaml"]),
                              description="Parameter file for the node (key it `/**:` to apply under a namespace)."),
        DeclareLaunchArgument("weights", default_value="",
                              description="Checkpoint file; empty = the weights shipped with hsm_ros."),
        DeclareLaunchArgument("deadline_ms", default_value="0.0",
                              description="Latency budget per frame in ms; 0 = no deadline."),
        DeclareLaunchArgument("image_transport", default_value="raw", choices=["raw", "compressed"],
                              description="How the images arrive: raw, or compressed (<image topic>/compressed)."),
        DeclareLaunchArgument("left_image", default_value="left/image_rect",
                              description="Left rectified image topic."),
        DeclareLaunchArgument("right_image", default_value="right/image_rect",
                              description="Right rectified image topic."),
        DeclareLaunchArgument("left_info", default_value="left/camera_info", description="Left camera_info topic."),
        DeclareLaunchArgument("right_info", default_value="right/camera_info",
                              description="Right camera_info topic."),
        DeclareLaunchArgument("lifecycle", default_value="false",
                              description="Start the managed node hsm_lifecycle_node instead of hsm_node."),
        DeclareLaunchArgument("point_cloud", default_value="false",
                              description="Also start stereo_image_proc's point_cloud_node on the disparity."),
        # point_cloud_node pairs the left image, both camera infos and the disparity by exact stamp
        # and keeps the last queue_size stamps of each (default 5). A frame's disparity arrives
        # hundreds of ms after its image (5-15 frames at 30 Hz, more for stage 3 on a CPU), by which
        # time a queue of 5 has dropped that image and no cloud is ever published. 30 covers 1 s at 30 Hz.
        DeclareLaunchArgument("point_cloud_queue_size", default_value="30",
                              description="point_cloud_node's queue_size, in frames: at least the disparity "
                                          "latency times the camera rate."),
    ]

    namespace = LaunchConfiguration("namespace")
    hsm_parameters = [
        LaunchConfiguration("params_file"),
        {
            "weights": ParameterValue(LaunchConfiguration("weights"), value_type=str),
            "deadline_ms": ParameterValue(LaunchConfiguration("deadline_ms"), value_type=float),
            "image_transport": ParameterValue(LaunchConfiguration("image_transport"), value_type=str),
        },
    ]
    # A remap matches a whole topic name, so <image>/compressed (image_transport:=compressed) is
    # remapped on its own.
    hsm_remappings = [
        ("left/image_rect", LaunchConfiguration("left_image")),
        ("right/image_rect", LaunchConfiguration("right_image")),
        ("left/image_rect/compressed", [LaunchConfiguration("left_image"), "/compressed"]),
        ("right/image_rect/compressed", [LaunchConfiguration("right_image"), "/compressed"]),
        ("left/camera_info", LaunchConfiguration("left_info")),
        ("right/camera_info", LaunchConfiguration("right_info")),
    ]
    hsm = Node(
        package="hsm_ros", executable="hsm_node", name="hsm_node", namespace=namespace,
        parameters=hsm_parameters, remappings=hsm_remappings, output="screen",
        condition=UnlessCondition(LaunchConfiguration("lifecycle")),
    )
    # The same node name, so that one parameter file and the same topics serve both variants.
    hsm_lifecycle = LifecycleNode(
        package="hsm_ros", executable="hsm_lifecycle_node", name="hsm_node", namespace=namespace,
        parameters=hsm_parameters, remappings=hsm_remappings, output="screen",
        condition=IfCondition(LaunchConfiguration("lifecycle")),
    )
    point_cloud = Node(
        package="stereo_image_proc", executable="point_cloud_node", name="point_cloud_node", namespace=namespace,
        parameters=[{
            "queue_size": ParameterValue(LaunchConfiguration("point_cloud_queue_size"), value_type=int),
            "image_transport": ParameterValue(LaunchConfiguration("image_transport"), value_type=str),
        }],
        # It subscribes to left/image_rect_color, right/camera_info and disparity (ours: same
        # namespace), and to the camera_info beside its left image (remapped as ours when that is
        # left/camera_info): a left_info elsewhere than beside left_image reaches hsm_node only.
        remappings=[
            ("left/image_rect_color", LaunchConfiguration("left_image")),
            ("left/camera_info", LaunchConfiguration("left_info")),
            ("right/camera_info", LaunchConfiguration("right_info")),
        ],
        output="screen",
        condition=IfCondition(LaunchConfiguration("point_cloud")),
    )
    return LaunchDescription([*arguments, hsm, hsm_lifecycle, point_cloud])
