"""Launch the falm_monitor node with its parameter file.

ros2 launch falm_monitor monitor.launch.py [config:=FILE] [namespace:=NS] [use_sim_time:=true]
Remap the inputs with e.g. `ros2 run ... --ros-args -r state:=/nav/odom`, or here via
the state_topic / reference_topic launch arguments.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription


def generate_launch_description():
    default_config = os.path.join(get_package_share_directory("falm_monitor"), "config",
                                  "monitor.yaml")
    config = LaunchConfiguration("config")
    namespace = LaunchConfiguration("namespace")
    use_sim_time = LaunchConfiguration("use_sim_time")
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value=default_config,
                              description="ROS 2 parameter file of the monitor"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of the node and its topics"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="use /clock (bag playback, simulation)"),
        DeclareLaunchArgument("state_topic", default_value="state",
                              description="navigation state topic"),
        DeclareLaunchArgument("reference_topic", default_value="reference",
                              description="reference (guidance) topic"),
        Node(
            package="falm_monitor",
            executable="monitor_node",
            name="falm_monitor",
            namespace=namespace,
            parameters=[config,
                        {"use_sim_time": ParameterValue(use_sim_time, value_type=bool)}],
            remappings=[("state", LaunchConfiguration("state_topic")),
                        ("reference", LaunchConfiguration("reference_topic"))],
            output="screen",
        ),
    ])
