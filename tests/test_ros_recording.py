"""Recording to rosbag2 (MCAP, version 9) and training on it offline, including a bag cut short by a kill."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import yaml
from rclpy.serialization import serialize_message

from agrl_ros.checkpoint import load_checkpoint
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.processes import NodeProcesses, ros_args
from agrl_ros.recording import BagWriter, is_complete, read_bag
from msg_spec import TOPICS, StepKey, TransitionCodec

NS = "/t_rec"
FAST = {"road_engine": "fast", "duration": 6, "vehicles_count": 20}
SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8}
REPLAY = TOPICS["replay"].name(NS)


def _write(path, n, close):
    codec = TransitionCodec(36, 3)
    writer = BagWriter(path, {REPLAY: TOPICS["replay"].msg_type})
    for i in range(n):
        msg = codec.encode_transition(StepKey.at(0, i, float(i)), np.zeros(36), 1, 0.1 * i, np.zeros(36), False, False)
        writer.write(REPLAY, 1_000 + i, serialize_message(msg))
    if close:
        writer.close()
    return writer


def test_complete_bag_is_rosbag2_v9_mcap(tmp_path):
    _write(tmp_path / "bag", 5, close=True)
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap" and meta["message_count"] == 5
    messages = list(read_bag(tmp_path / "bag"))
    assert [TransitionCodec(36, 3).decode_transition(m.decode()).key.step for m in messages] == list(range(5))


def test_truncated_bag_reads_what_it_holds(tmp_path, caplog):
    writer = _write(tmp_path / "live", 30, close=False)  # flushed per message, never closed: as if killed
    shutil.copytree(tmp_path / "live", tmp_path / "cut")
    writer.close()
    mcap = next((tmp_path / "cut").glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) - 50])  # and the last record torn in half
    assert not is_complete(tmp_path / "cut")
    with caplog.at_level(logging.WARNING):
        messages = list(read_bag(tmp_path / "cut"))
    assert 25 <= len(messages) < 30
    assert "cut short" in caplog.text
    keys = [TransitionCodec(36, 3).decode_transition(m.decode()).key.step for m in messages]
    assert keys == list(range(len(messages)))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    with AgrlClient(NS, name="t_rec_client") as client, NodeProcesses() as procs:
        procs.start("decision_node", namespace=NS)
        # The recorders match the publishers already in the graph (the decision node's maneuver) at start.
        maneuver = TOPICS["maneuver"].name(NS)
        assert client.spin_until(lambda: client.node.count_publishers(maneuver) > 0, 60.0), procs.log("decision_node")
        # `agrl record` (the command) for the complete bag; the recorder node itself for the one we kill.
        with open(root / "record.log", "wb") as log:
            cli = subprocess.Popen(
                [sys.executable, "-m", "agrl_ros.cli", "record", str(root / "full"), "--namespace", NS, "--until-done"],
                stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))  # fmt: skip
        procs.procs["agrl_record"] = cli
        killed = procs.start("recorder_node", {"output": str(root / "killed"), "topics": ["replay"]}, namespace=NS)
        assert client.spin_until(lambda: client.node.count_subscribers(REPLAY) >= 2, 60.0)
        client.spin_until(lambda: False, 0.5)
        bridge = procs.start(
            "sim_bridge_node",
            {
                "episodes": 2,
                "scenario_config": json.dumps(FAST),
                "wait_for_subscribers": ["episode:2", "replay:2", "observation:2", "step", "clock"],
            },
            namespace=NS,
        )
        ends = client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        assert cli.wait(30) == 0, (root / "record.log").read_text()[-2000:]
        client.spin_until(lambda: False, 0.5)
        killed.send_signal(signal.SIGKILL)
        killed.wait(10)
        yield {"root": root, "ends": ends, "procs": procs}


def test_record_a_run(recorded):
    root, steps = recorded["root"], sum(e["steps"] for e in recorded["ends"])
    assert is_complete(root / "full")
    topics = [m.topic for m in read_bag(root / "full")]
    assert topics.count(REPLAY) == steps and topics.count(TOPICS["observation"].name(NS)) == steps
    assert topics.count(TOPICS["maneuver"].name(NS)) == steps and TOPICS["clock"].name(NS) in topics
    assert not is_complete(root / "killed")
    assert len(list(read_bag(root / "killed"))) == steps  # every message was on disk before the kill


def test_offline_training_on_the_killed_recording(recorded):
    root = recorded["root"]
    out = root / "offline"
    params = {"mode": "offline", "bag": str(root / "killed"), "checkpoint_dir": str(out),
              "agent_overrides": json.dumps(SMALL), "offline_epochs": 2}  # fmt: skip
    proc = subprocess.run([sys.executable, "-m", "agrl_ros.nodes.trainer_node", *ros_args(params, NS)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "cut short" in proc.stdout + proc.stderr
    (checkpoint,) = [p for p in out.glob("agrl_lane-change_*.pt") if not p.name.endswith(".state.pt")]
    ck = load_checkpoint(checkpoint)
    steps = sum(e["steps"] for e in recorded["ends"])
    assert ck.extra["step_count"] == 2 * steps and ck.extra["update_count"] > 0
