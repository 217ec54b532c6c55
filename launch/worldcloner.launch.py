"""Start env_node, rule_model_node and policy_node (for a full ROS 2 install with launch_ros).

    ros2 launch worldcloner_ros worldcloner.launch.py [config:=<params.yaml>] [namespace:=worldcloner]
        [record:=true [bag:=<new bag directory>]]

Parameters come from config/worldcloner.yaml (installed under share/worldcloner_ros/config)
unless ``config`` names another file. ``record:=true`` adds recorder_node, which records
every topic of the run into a bag (MCAP, rosbag2 layout: ``ros2 bag info <bag>``).
Without launch_ros (e.g. ROS from PyPI) use
scripts/run, or start the three executables by hand as docs/ros.md shows.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "worldcloner_ros"
#: (executable, node name) of each node; names match the parameter file's keys.
NODES = (("env_node", "env"), ("rule_model_node", "rule_model"), ("policy_node", "policy"))


def generate_launch_description() -> LaunchDescription:
    config = LaunchConfiguration("config")
    namespace = LaunchConfiguration("namespace")
    default_config = PathJoinSubstitution([FindPackageShare(PACKAGE), "config", "worldcloner.yaml"])
    arguments = [
        DeclareLaunchArgument("config", default_value=default_config, description="parameter file of the three nodes"),
        DeclareLaunchArgument("namespace", default_value="worldcloner", description="namespace of the nodes and their topics"),
        DeclareLaunchArgument("record", default_value="false",
                              description="also start recorder_node (a bag of the run)"),
        DeclareLaunchArgument("bag", default_value="",
                              description="recorder_node's new bag directory (empty: ROS_HOME)"),
    ]
    nodes = [
        Node(package=PACKAGE, executable=executable, name=name, namespace=namespace, parameters=[config], output="screen")
        for executable, name in NODES
    ]
    recorder = Node(package=PACKAGE, executable="recorder_node", name="recorder",
                    namespace=namespace, parameters=[config, {"bag": LaunchConfiguration("bag")}],
                    output="screen",
                    condition=IfCondition(LaunchConfiguration("record")))
    return LaunchDescription(arguments + [recorder] + nodes)
