"""Launch flat_registration_node with the shipped parameters (needs a full ROS 2 install with launch_ros).

    ros2 launch flat_ros flat_registration.launch.py source_topic:=/points target_topic:=/submap \
        namespace:=robot1 use_sim_time:=true params_file:=/path/to/my_params.yaml

The node's entry point applies the shipped Fast DDS profile (config/fastdds.xml, docs/dds.md) unless
FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE is set in the environment ``ros2 launch`` runs in.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    """The node, its parameter file, input remappings, namespace and use_sim_time as launch arguments."""
    default_params = os.path.join(get_package_share_directory("flat_ros"), "config", "flat_node.yaml")
    arguments = [
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="YAML parameter file (a /** section)"),
        DeclareLaunchArgument("namespace", default_value="", description="Namespace of the node"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="Use /clock (bag replay, simulation) instead of the wall clock"),
        DeclareLaunchArgument("source_topic", default_value="/points",
                              description="PointCloud2 topic of the source clouds (every mode)"),
        DeclareLaunchArgument("target_topic", default_value="/submap",
                              description="PointCloud2 topic of the target clouds (pair, latest_target)"),
    ]
    node = Node(
        package="flat_ros",
        executable="flat_registration_node",
        name="flat_registration_node",
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        parameters=[LaunchConfiguration("params_file"), {"use_sim_time": LaunchConfiguration("use_sim_time")}],
        remappings=[("~/source", LaunchConfiguration("source_topic")),
                    ("~/target", LaunchConfiguration("target_topic"))],
    )
    return LaunchDescription(arguments + [node])
