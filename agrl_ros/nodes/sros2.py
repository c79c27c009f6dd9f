"""SROS2 access-control policy for an agrl loop or fleet: which node publishes and subscribes which topic.

    python -m agrl_ros.nodes.sros2 --namespace /agrl [--actors N] [--no-trainer] > agrl_policy.xml
    ros2 security create_keystore keystore
    ros2 security create_permission keystore /agrl/decision_node agrl_policy.xml      # one per enclave

The policy follows ros2/sros2's policy schema (version 0.2.0: policy / enclaves / enclave[path] / profiles /
profile[ns, node] / topics[publish|subscribe] / services[reply|request]). Each node gets its own enclave
``<ns>/<node>`` (start it with ``--ros-args --enclave <ns>/<node>``), allowed exactly the topics of
``msg_spec.TOPICS`` it uses (the node nodes and remaps come from ``agrl_ros.nodes.fleet.plan``), plus what every
rclpy node needs (rosout, parameter events, its own parameter services). No rclpy here.
"""

from __future__ import annotations

import argparse
import sys
from xml.etree import ElementTree as ET

from msg_spec import TOPICS

# What each node subscribes to (what it publishes is TOPICS[key].publisher). The recorder may record any topic.
SUBSCRIBES = {
    "decision_node": ("observation", "checkpoint", "spec"),
    "sim_bridge_node": ("maneuver", "recorder_status"),
    "trainer_node": ("replay", "spec", "episode"),
    "recorder_node": tuple(key for key in TOPICS if TOPICS[key].publisher != "recorder_node"),
}
PER_ACTOR = ("replay", "spec", "episode")  # what a fleet's trainer subscribes to under each actor namespace
PARAMETER_SERVICES = (
    "describe_parameters",
    "get_parameter_types",
    "get_parameters",
    "get_type_description",
    "list_parameters",
    "set_parameters",
    "set_parameters_atomically",
)
POLICY_VERSION = "0.2.0"


def _topic_list(parent: ET.Element, rule: str, names: list[str]) -> None:
    if names:
        element = ET.SubElement(parent, "topics", {rule: "ALLOW"})
        for name in sorted(set(names)):
            ET.SubElement(element, "topic").text = name


def policy(namespace: str = "/agrl", actors: int = 0, trainer: bool = True, recorder: bool = True) -> ET.Element:
    """The policy tree for ``fleet.plan(actors, namespace, trainer=trainer)`` (plus one recorder per loop)."""
    from agrl_ros.nodes.fleet import plan

    specs = [(s.executable, s.namespace, s.remap, s.params) for s in plan(actors, namespace, trainer=trainer)]
    if recorder:
        loops = sorted({ns for executable, ns, _, _ in specs if executable == "sim_bridge_node"})
        specs += [("recorder_node", ns, {}, {}) for ns in loops]
    root = ET.Element("policy", {"version": POLICY_VERSION})
    enclaves = ET.SubElement(root, "enclaves")
    for executable, ns, remap, params in specs:
        enclave = ET.SubElement(enclaves, "enclave", {"path": f"{ns.rstrip('/')}/{executable}"})
        profile = ET.SubElement(ET.SubElement(enclave, "profiles"), "profile", {"ns": ns, "node": executable})

        def name(key: str, under: str = "", remap: dict[str, str] = remap) -> str:
            relative = TOPICS[key].relative
            target = remap.get(relative, relative)
            return f"{under}/{target}" if under and not target.startswith("/") else target

        published = [name(k) for k, t in TOPICS.items() if t.publisher == executable]
        subscribed = [name(k) for k in SUBSCRIBES[executable]]
        if executable == "trainer_node" and params.get("actors"):
            subscribed = [name(k, actor) for actor in params["actors"] for k in PER_ACTOR]
        _topic_list(profile, "publish", published + ["/rosout", "/parameter_events"])
        _topic_list(profile, "subscribe", subscribed + ["/parameter_events"])
        services = ET.SubElement(profile, "services", {"reply": "ALLOW"})
        for service in PARAMETER_SERVICES:
            ET.SubElement(services, "service").text = f"~/{service}"
    ET.indent(root)
    return root


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agrl_ros.nodes.sros2", description=__doc__.splitlines()[0])
    parser.add_argument("--namespace", default="/agrl", help="namespace of the loop or fleet (default /agrl)")
    parser.add_argument("--actors", type=int, default=0, help="0 = one loop; N = a fleet of N actors (default 0)")
    parser.add_argument("--no-trainer", action="store_true", help="a single loop without the online trainer")
    parser.add_argument("--no-recorder", action="store_true", help="no recorder enclave")
    args = parser.parse_args(argv)
    tree = policy(args.namespace, args.actors, not args.no_trainer, not args.no_recorder)
    sys.stdout.write('<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(tree, encoding="unicode") + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
