"""launch/agrl.launch.py (issue 13 §4) and the plan it starts.

`launch` and `launch_ros` are not installable here (not on PyPI): what can be checked without them is checked
(every parameter the plan hands a node is one that node declares; the launch file's arguments reach the plan;
package.xml names the packages the launch file and nodes import). Where `launch_ros` imports, the file is
loaded and its nodes built for a single loop and a fleet.
"""

from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest

from agrl_ros.nodes.fleet import plan

REPO = Path(__file__).resolve().parents[2]
LAUNCH = REPO / "launch" / "agrl.launch.py"
BUILTIN = {"use_sim_time"}  # declared by rclpy itself


def _declared(executable: str) -> set[str]:
    source = (REPO / "agrl_ros" / "nodes" / f"{executable}.py").read_text()
    return set(re.findall(r'declare(?:_json_object)?\(\s*self,\s*"([a-z_]+)"', source))


def test_every_planned_parameter_is_declared_by_its_node():
    for nodes in (plan(0, trainer=True, use_sim_time=True), plan(3, use_sim_time=True, steps_per_actor=10)):
        for node in nodes:
            unknown = set(node.params) - _declared(node.executable) - BUILTIN
            assert not unknown, (node.executable, unknown)  # rclpy would ignore them silently


def test_launch_arguments_all_reach_the_plan():
    tree = ast.parse(LAUNCH.read_text())
    arguments = next(
        ast.literal_eval(n.value)
        for n in ast.walk(tree)
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "ARGUMENTS"
    )
    used = {
        n.args[0].value
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and getattr(n.func, "id", "") == "value"
        and n.args
        and isinstance(n.args[0], ast.Constant)
    }
    assert set(arguments) == used, set(arguments) ^ used
    assert {"namespace", "actors", "method", "seed", "prior", "use_sim_time"} <= set(arguments)


def test_the_example_params_file_names_only_declared_parameters():
    """config/agrl_params.yaml (launch's params_file:=): a typo there would only be warned about at run time."""
    import yaml

    params = yaml.safe_load((REPO / "config" / "agrl_params.yaml").read_text())
    assert {key.rsplit("/", 1)[-1] for key in params} == {"decision_node", "sim_bridge_node", "trainer_node"}
    for key, body in params.items():
        executable = key.rsplit("/", 1)[-1]
        unknown = set(body["ros__parameters"]) - _declared(executable) - BUILTIN
        assert not unknown, (executable, unknown)


def test_package_xml_declares_what_launch_and_nodes_import():
    text = (REPO / "package.xml").read_text()
    for dep in ("launch", "launch_ros", "rcl_interfaces", "sensor_msgs", "visualization_msgs", "rclpy", "std_msgs"):
        assert f"<exec_depend>{dep}</exec_depend>" in text, dep


def test_launch_file_builds_a_loop_and_a_fleet():
    if importlib.util.find_spec("launch_ros") is None:
        pytest.skip("launch_ros is not installed here (part of a ROS 2 install, not on PyPI)")
    from launch.actions import OpaqueFunction
    from launch_ros.actions import Node

    from launch import LaunchContext

    spec = importlib.util.spec_from_file_location("agrl_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    for actors, bridge, expected in (("0", "true", 2), ("2", "true", 5), ("0", "false", 1)):
        context = LaunchContext()
        for entity in description.entities:
            if not isinstance(entity, OpaqueFunction):
                entity.visit(context)
        context.launch_configurations["actors"] = actors
        context.launch_configurations["bridge"] = bridge
        opaque = next(e for e in description.entities if isinstance(e, OpaqueFunction))
        nodes = [a for a in opaque.execute(context) if isinstance(a, Node)]
        assert len(nodes) == expected
