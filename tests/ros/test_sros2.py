"""The SROS2 permissions policy (agrl_ros.nodes.sros2) follows ros2/sros2's policy schema (version 0.2.0) and
allows a real decision node exactly the topics it uses (DDS-Security itself cannot run on this machine's
PyPI Fast DDS build, so the enclave is not enforced here)."""

from __future__ import annotations

import subprocess
import sys
from xml.etree import ElementTree as ET

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.processes import NodeProcesses
from agrl_ros.nodes.sros2 import policy

# ros2/sros2 sros2/policy/schemas/policy.xsd, version 0.2.0: element -> (required attributes, optional, children)
SCHEMA = {
    "policy": ({"version"}, set(), {"enclaves"}),
    "enclaves": (set(), set(), {"enclave"}),
    "enclave": ({"path"}, set(), {"profiles"}),
    "profiles": (set(), {"type"}, {"profile", "metadata"}),
    "profile": ({"ns", "node"}, set(), {"topics", "services", "actions"}),
    "topics": (set(), {"publish", "subscribe"}, {"topic"}),
    "services": (set(), {"reply", "request"}, {"service"}),
    "topic": (set(), set(), set()),
    "service": (set(), set(), set()),
}


def _check(element):
    required, optional, children = SCHEMA[element.tag]
    assert required <= set(element.attrib) <= required | optional, (element.tag, element.attrib)
    assert all(
        value in ("ALLOW", "DENY")
        for key, value in element.attrib.items()
        if key in ("publish", "subscribe", "reply", "request")
    )
    assert {child.tag for child in element} <= children, (element.tag, [c.tag for c in element])
    if element.tag in ("topics", "services", "enclaves", "enclave", "profiles"):
        assert len(element) >= 1, element.tag
    if element.tag in ("topic", "service"):
        assert element.text and not len(element)
    for child in element:
        _check(child)


def _resolve(name, ns):
    return name if name.startswith("/") else f"{ns.rstrip('/')}/{name}"


def test_policies_follow_the_schema():
    for tree in (policy("/agrl"), policy("/fleet", actors=3), policy("/agrl", trainer=False, recorder=False)):
        assert tree.attrib["version"] == "0.2.0"
        _check(tree)
    out = subprocess.run(
        [sys.executable, "-m", "agrl_ros.nodes.sros2", "--actors", "2"], capture_output=True, text=True
    )
    assert out.returncode == 0 and ET.fromstring(out.stdout.split("\n", 1)[1]).tag == "policy"
    paths = {e.attrib["path"] for e in policy("/fleet", actors=2).iter("enclave")}
    assert {"/fleet/trainer_node", "/fleet/actor1/decision_node", "/fleet/actor0/recorder_node"} <= paths


def test_a_real_decision_node_uses_only_what_its_enclave_allows():
    ns = "/t_sros"
    profile = next(p for p in policy(ns).iter("profile") if p.attrib["node"] == "decision_node")
    allowed = {
        rule: {_resolve(t.text, ns) for topics in profile.iter("topics") if rule in topics.attrib for t in topics}
        for rule in ("publish", "subscribe")
    }
    with AgrlClient(ns, name="t_sros_client") as client, NodeProcesses() as procs:
        procs.start("decision_node", namespace=ns)
        node = client.node

        def endpoints():
            names = {n for n, _ in node.get_node_names_and_namespaces() if n == "decision_node"}
            if not names:
                return None
            pubs = {t for t, _ in node.get_publisher_names_and_types_by_node("decision_node", ns)}
            subs = {t for t, _ in node.get_subscriber_names_and_types_by_node("decision_node", ns)}
            return pubs, subs

        assert client.spin_until(lambda: (e := endpoints()) is not None and f"{ns}/policy" in e[0], 60.0)
        client.spin_until(lambda: False, 1.0)
        published, subscribed = endpoints()
    assert published <= allowed["publish"], published - allowed["publish"]
    assert subscribed <= allowed["subscribe"], subscribed - allowed["subscribe"]
    assert f"{ns}/maneuver" in published and f"{ns}/observation" in subscribed
