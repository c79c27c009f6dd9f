"""Launch AGRL on a ROS 2 install: the closed loop, or a fleet of N actors feeding one trainer.

    ros2 launch agrl_ros agrl.launch.py                                   # bridge + decision node in /agrl
    ros2 launch agrl_ros agrl.launch.py scenario:=merging episodes:=5 trainer:=true method:=dueling
    ros2 launch agrl_ros agrl.launch.py actors:=4 steps:=5000 method:=agrl seed:=1   # /agrl/actor0..3 + trainer
    ros2 launch agrl_ros agrl.launch.py bridge:=false params_file:=config/agrl_params.yaml  # beside your simulator

The nodes, their namespaces, parameters and remaps come from ``agrl_ros.nodes.fleet.plan``, the same plan
``agrl fleet`` starts as processes. Namespaces are ``Node(namespace=...)`` (every topic name is relative);
``use_sim_time`` (default true) makes each node follow its own bridge's clock (``/clock`` remapped to
``<ns>/clock``), except a fleet's trainer, which hears N clocks and keeps wall time. The whole launch shuts
down when the run is over, so no node is left running: when the trainer exits (once every bridge is done, all
their transitions are in and its final checkpoint is announced), or without a trainer when the bridge exits.
With ``bridge:=false`` no bridge is started (the decision node, and the trainer if asked, beside a simulator of
one's own; docs/own_simulator.md): the launch then runs until it is stopped, unless a trainer ends it.
``params_file:=`` adds a ROS parameters YAML to every node; its values win over the launch arguments.

Needs ``launch`` and ``launch_ros`` (part of every ROS 2 install; not on PyPI, so the pip set-up uses
``agrl demo`` and ``agrl fleet`` instead).
"""

from typing import Any

from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from agrl_ros.nodes.fleet import plan
from launch import LaunchDescription

ARGUMENTS = {
    "namespace": ("/agrl", "namespace of the loop, or of the fleet (actors are <namespace>/actor<i>)"),
    "actors": ("0", "0 = one closed loop in the namespace; N = N actor pairs feeding one trainer"),
    "scenario": ("lane-change", "lane-change, yielding or merging"),
    "episodes": ("0", "episodes each bridge runs (0 = until stopped or steps)"),
    "steps": ("0", "decisions each bridge runs, finishing its episode (0 = no limit)"),
    "mode": ("lockstep", "lockstep or free"),
    "decision_timeout_s": ("1.0", "lock-step wait for each maneuver"),
    "checkpoint": ("", "initial policy of the decision nodes (empty = the scenario's shipped policy)"),
    "exploration": ("false", "single loop: attribution-guided exploration (a fleet's actors always explore)"),
    "metric": ("euclidean", "exploration metric: euclidean, cosine, signflip, topk, random"),
    "trainer": ("false", "single loop: also run the online trainer (a fleet always has one)"),
    "method": ("agrl", "the trainer's method (agrl_ros.hyperparams.METHODS)"),
    "seed": ("0", "seed of the trainer, the bridges (actor i: seed + 10000 i) and the decision nodes"),
    "prior": ("", "the trainer's global prior for the gated methods (empty = the scenario's shipped one)"),
    "checkpoint_dir": ("agrl_checkpoints", "where the trainer writes checkpoints"),
    "use_sim_time": ("true", "nodes follow their bridge's simulation clock"),
    "bridge": ("true", "start the sim bridge(s); false = the decision node (and trainer) beside your own simulator"),
    "params_file": ("", "a ROS parameters YAML for every node (e.g. config/agrl_params.yaml); wins over arguments"),
}


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("1", "true", "yes", "on")


def _nodes(context: Any) -> list[Any]:
    def value(name: str) -> str:
        return LaunchConfiguration(name).perform(context)

    actors = int(value("actors"))
    decision = {"checkpoint": value("checkpoint"), "metric": value("metric")}
    if actors == 0:
        decision["exploration"] = _truthy(value("exploration"))
    learner = {"checkpoint_dir": value("checkpoint_dir"), **({"prior": value("prior")} if value("prior") else {})}
    specs = plan(
        actors,
        value("namespace"),
        value("scenario"),
        value("method"),
        int(value("seed")),
        steps_per_actor=int(value("steps")),
        episodes=int(value("episodes")),
        trainer=_truthy(value("trainer")),
        use_sim_time=_truthy(value("use_sim_time")),
        bridge={"mode": value("mode"), "decision_timeout_s": float(value("decision_timeout_s"))},
        decision=decision,
        learner=learner,
    )
    if not _truthy(value("bridge")):
        specs = [s for s in specs if s.executable != "sim_bridge_node"]
    params_file = value("params_file")
    nodes = [
        Node(
            package="agrl_ros",
            executable=s.executable,
            name=s.executable,
            namespace=s.namespace,
            parameters=[s.params, *([params_file] if params_file else [])],
            remappings=list(s.remap.items()),
            output="screen",
        )
        for s in specs
    ]
    # What ends the run: the trainer, if there is one (it exits once every bridge is done, all their
    # transitions are in and its final checkpoint is announced), else the bridges (every one of them).
    trainers = [node for node, s in zip(nodes, specs, strict=True) if s.executable == "trainer_node"]
    ending = trainers or [node for node, s in zip(nodes, specs, strict=True) if s.executable == "sim_bridge_node"]
    exited: set[int] = set()

    def on_exit(event: Any, _context: Any) -> list[Any]:
        exited.add(id(event.action))
        if len(exited) < len(ending):
            return []
        return [EmitEvent(event=Shutdown(reason="the run is over"))]

    handlers = [RegisterEventHandler(OnProcessExit(target_action=node, on_exit=on_exit)) for node in ending]
    return [*nodes, *handlers]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription(
        [
            *(
                DeclareLaunchArgument(name, default_value=default, description=text)
                for name, (default, text) in ARGUMENTS.items()
            ),
            OpaqueFunction(function=_nodes),
        ]
    )
