"""A recording started before the bridge's first step holds every maneuver of the run, however late the
decision node comes (issue 23, defect 6: with a fixed 3 s wait, a recorder started first missed 88-90 of 400)."""

from __future__ import annotations

import json

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.processes import NodeProcesses
from agrl_ros.recording import read_bag
from msg_spec import TOPICS, decode_json

NS = "/t_rec_first"
FAST = {"road_engine": "fast", "duration": 6, "vehicles_count": 20}


def test_recorder_started_first_holds_every_maneuver(tmp_path):
    """docs/ros.md's order: recorder, then decision node, then bridge; the decision node starts only after the
    recorder has waited longer than any fixed bound it could have used."""
    with AgrlClient(NS, name="t_rec_first_client") as client, NodeProcesses() as procs:
        status = client.collect("recorder_status")
        recorder = procs.start("recorder_node", {"output": str(tmp_path / "bag"), "until_done": True}, namespace=NS)
        assert client.spin_until(lambda: bool(status), 60.0), procs.log("recorder_node")
        assert decode_json(status[-1])["ready"] is False  # no decision node has matched it yet
        client.spin_until(lambda: False, 4.0)
        procs.start("decision_node", namespace=NS)
        ready = lambda: bool(status) and decode_json(status[-1])["ready"] is True  # noqa: E731
        assert client.spin_until(ready, 60.0), procs.log("recorder_node")
        params = {"episodes": 1, "env": json.dumps(FAST), "wait_for_subscribers": ["episode:2"]}
        bridge = procs.start("sim_bridge_node", params, namespace=NS)  # episode:2 = the recorder and this client
        ends = client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        assert recorder.wait(30) == 0, procs.log("recorder_node")[-2000:] + procs.log("sim_bridge_node")[-2000:]
    steps = sum(e["steps"] for e in ends)
    topics = [m.topic for m in read_bag(tmp_path / "bag")]
    assert steps > 0
    for key in ("observation", "maneuver", "step", "replay"):
        assert topics.count(TOPICS[key].name(NS)) == steps, (key, topics.count(TOPICS[key].name(NS)), steps)
