"""Launch the AGRL loop on a ROS 2 install: sim bridge, decision node and (optionally) the online trainer.

    ros2 launch agrl_ros agrl.launch.py
    ros2 launch agrl_ros agrl.launch.py scenario:=lane-change episodes:=5 exploration:=true trainer:=true

Needs ``launch`` and ``launch_ros`` (part of every ROS 2 desktop install; not on PyPI, so the pip set-up
uses ``agrl demo`` instead, which starts the same executables as processes).
"""

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription

ARGUMENTS = {
    "namespace": ("/agrl", "prefix of every agrl topic"),
    "scenario": ("lane-change", "lane-change, yielding or merging"),
    "episodes": ("0", "episodes the bridge runs (0 = until stopped)"),
    "mode": ("lockstep", "lockstep or free"),
    "decision_timeout_s": ("1.0", "lock-step wait for each maneuver"),
    "checkpoint": ("", "policy checkpoint (empty = the shipped policy)"),
    "exploration": ("false", "attribution-guided exploration in the decision node"),
    "metric": ("euclidean", "exploration metric: euclidean, cosine, signflip, topk, random"),
    "trainer": ("false", "also run the online trainer"),
    "checkpoint_dir": ("agrl_checkpoints", "where the trainer writes checkpoints"),
}


def generate_launch_description() -> LaunchDescription:
    arg = {name: LaunchConfiguration(name) for name in ARGUMENTS}
    ns = {"namespace": arg["namespace"]}
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=text)
          for name, (default, text) in ARGUMENTS.items()),
        Node(package="agrl_ros", executable="decision_node", name="decision_node", output="screen",
             parameters=[{**ns, "checkpoint": arg["checkpoint"], "exploration": arg["exploration"],
                          "metric": arg["metric"]}]),
        Node(package="agrl_ros", executable="sim_bridge_node", name="sim_bridge_node", output="screen",
             parameters=[{**ns, "scenario": arg["scenario"], "episodes": arg["episodes"], "mode": arg["mode"],
                          "decision_timeout_s": arg["decision_timeout_s"]}]),
        Node(package="agrl_ros", executable="trainer_node", name="trainer_node", output="screen",
             condition=IfCondition(arg["trainer"]),
             parameters=[{**ns, "scenario": arg["scenario"], "checkpoint_dir": arg["checkpoint_dir"]}]),
    ])  # fmt: skip
