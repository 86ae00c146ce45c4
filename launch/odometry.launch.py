"""Launch the PointDifformer odometry node with the package's parameter file.

    ros2 launch pointdifformer_ros odometry.launch.py points_topic:=/velodyne_points base_frame:=base_link rviz:=true

Arguments: ``points_topic`` (remapped to the node's ``points``), ``params_file`` (default: the
installed config/pointdifformer.yaml), ``rviz`` (true: also start rviz2 with config/pointdifformer.rviz,
its cloud topic and fixed frame set from ``points_topic`` and ``odom_frame``) and, for the
parameters most often changed, one argument each; an argument left empty keeps the file's value.
"""
import hashlib
import os
import tempfile

import yaml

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
    "model_schedule": ("model_schedule", "str"),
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


def rviz_config(template: str, points_topic: str, fixed_frame: str) -> str:
    """The RViz config text ``template`` with its PointCloud2 topic and fixed frame replaced."""
    config = yaml.safe_load(template)
    manager = config["Visualization Manager"]
    clouds = [d for d in manager["Displays"] if d["Class"] == "rviz_default_plugins/PointCloud2"]
    for display in clouds:
        display["Topic"]["Value"] = points_topic
    manager["Global Options"]["Fixed Frame"] = fixed_frame
    return yaml.safe_dump(config, sort_keys=False)


def _rviz(context):
    if not _convert("rviz", LaunchConfiguration("rviz").perform(context), "bool"):
        return []
    with open(os.path.join(get_package_share_directory("pointdifformer_ros"), "config", "pointdifformer.rviz")) as f:
        text = rviz_config(f.read(), LaunchConfiguration("points_topic").perform(context),
                           LaunchConfiguration("odom_frame").perform(context) or "odom")
    # named by content: the same settings reuse one file, concurrent launches with others do not clash
    path = os.path.join(tempfile.gettempdir(), f"pointdifformer-{hashlib.sha1(text.encode()).hexdigest()[:12]}.rviz")
    partial = f"{path}.{os.getpid()}"
    with open(partial, "w") as f:
        f.write(text)
    os.replace(partial, path)
    sim_time = LaunchConfiguration("use_sim_time").perform(context)
    return [Node(package="rviz2", executable="rviz2", name="rviz2", output="screen", arguments=["-d", path],
                 parameters=[{"use_sim_time": _convert("use_sim_time", sim_time, "bool")}] if sim_time else [])]


def generate_launch_description():
    share = get_package_share_directory("pointdifformer_ros")
    arguments = [
        DeclareLaunchArgument("points_topic", default_value="/points", description="PointCloud2 input topic"),
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "pointdifformer.yaml"),
                              description="node parameter file"),
        DeclareLaunchArgument("rviz", default_value="false", description="true: also start rviz2 (needs rviz2)"),
    ]
    arguments += [DeclareLaunchArgument(argument, default_value="",
                                        description=f"node parameter {parameter} (empty: from params_file)")
                  for argument, (parameter, _) in PARAMETER_ARGUMENTS.items()]
    return LaunchDescription(arguments + [OpaqueFunction(function=_node), OpaqueFunction(function=_rviz)])
