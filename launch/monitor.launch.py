"""Launch the falm_monitor node with its parameter file.

ros2 launch falm_monitor monitor.launch.py [config:=FILE] [namespace:=NS] [use_sim_time:=true]
    [state_topic:=T] [reference_topic:=T] [lifecycle:=true [autostart:=false]]

``config`` is a ROS 2 parameter file keyed ``/**:`` (the shipped ones and ``falm
calibrate``'s are), so it applies under any namespace. ``lifecycle:=true`` runs the
managed node (``monitor_lifecycle_node``) and, unless ``autostart:=false``, takes it
through configure and activate; otherwise a supervisor drives it through its
``change_state`` service. The state_topic / reference_topic arguments remap the
relative ``state`` and ``reference`` inputs.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition, UnlessCondition
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from launch_ros.parameter_descriptions import ParameterValue
from lifecycle_msgs.msg import Transition

from launch import LaunchDescription


def generate_launch_description():
    default_config = os.path.join(get_package_share_directory("falm_monitor"), "config",
                                  "monitor.yaml")
    config = LaunchConfiguration("config")
    lifecycle = LaunchConfiguration("lifecycle")
    autostart = PythonExpression(["'", lifecycle, "'.lower() == 'true' and '",
                                  LaunchConfiguration("autostart"), "'.lower() == 'true'"])
    common = {
        "package": "falm_monitor",
        "name": "falm_monitor",
        "namespace": LaunchConfiguration("namespace"),
        "parameters": [config, {"use_sim_time": ParameterValue(
            LaunchConfiguration("use_sim_time"), value_type=bool)}],
        "remappings": [("state", LaunchConfiguration("state_topic")),
                       ("reference", LaunchConfiguration("reference_topic"))],
        "output": "screen",
    }
    plain = Node(executable="monitor_node", condition=UnlessCondition(lifecycle), **common)
    managed = LifecycleNode(executable="monitor_lifecycle_node",
                            condition=IfCondition(lifecycle), **common)

    def change(transition, condition=None):
        return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(managed),
                                           transition_id=transition), condition=condition)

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
        DeclareLaunchArgument("lifecycle", default_value="false",
                              description="run the managed (lifecycle) node"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="with lifecycle: configure and activate it"),
        plain,
        managed,
        # configured once the process is up; activated once configuring has made it
        # inactive (not after a later deactivate: a supervisor's choice stands)
        RegisterEventHandler(OnStateTransition(
            target_lifecycle_node=managed, start_state="configuring", goal_state="inactive",
            entities=[change(Transition.TRANSITION_ACTIVATE)]), condition=IfCondition(autostart)),
        change(Transition.TRANSITION_CONFIGURE, IfCondition(autostart)),
    ])
