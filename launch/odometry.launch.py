"""Launch the PointDifformer odometry node with the package's parameter file.

    ros2 launch pointdifformer_ros odometry.launch.py points_topic:=/velodyne_points base_frame:=base_link

Arguments: ``points_topic`` (remapped to the node's ``points``), ``params_file`` (default: the
installed config/pointdifformer.yaml) and, for the parameters most often changed, one argument
each; an argument left empty keeps the file's value.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

# Launch argument -> node parameter it overrides, and how the text is converted.
PARAMETER_ARGUMENTS = {
    "model_path": ("model_path", "str"),
    "device": ("device", "str"),
    "refinement": ("refinement", "str"),
    "initial_guess": ("initial_guess", "str"),
    "odom_frame": ("odom_frame", "str"),
    "base_frame": ("base_frame", "str"),
    "lidar_frame": ("lidar_frame", "str"),
    "publish_tf": ("publish_tf", "bool"),
    "invert_tf": ("invert_tf", "bool"),
    "qos_reliability": ("qos_reliability", "str"),
    "use_sim_time": ("use_sim_time", "bool"),
}


def _convert(argument, text, kind):
    if kind == "bool":
        if text.lower() not in ("true", "false"):
            raise ValueError(f"launch argument {argument} must be true or false, got {text!r}")
        return text.lower() == "true"
    return text


def _node(context):
    overrides = {}
    for argument, (parameter, kind) in PARAMETER_ARGUMENTS.items():
        text = LaunchConfiguration(argument).perform(context)
        if text != "":
            overrides[parameter] = _convert(argument, text, kind)
    return [Node(
        package="pointdifformer_ros",
        executable="odometry_node",
        name="pointdifformer",
        output="screen",
        parameters=[LaunchConfiguration("params_file").perform(context), overrides],
        remappings=[("points", LaunchConfiguration("points_topic").perform(context))],
    )]


def generate_launch_description():
    share = get_package_share_directory("pointdifformer_ros")
    arguments = [
        DeclareLaunchArgument("points_topic", default_value="/points", description="PointCloud2 input topic"),
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "pointdifformer.yaml"),
                              description="node parameter file"),
    ]
    arguments += [DeclareLaunchArgument(argument, default_value="",
                                        description=f"node parameter {parameter} (empty: from params_file)")
                  for argument, (parameter, _) in PARAMETER_ARGUMENTS.items()]
    return LaunchDescription(arguments + [OpaqueFunction(function=_node)])
