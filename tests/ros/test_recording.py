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
                stdout=log,
                stderr=subprocess.STDOUT,
                env=dict(os.environ),
            )
        procs.procs["agrl_record"] = cli
        killed = procs.start("recorder_node", {"output": str(root / "killed"), "topics": ["replay"]}, namespace=NS)
        assert client.spin_until(lambda: client.node.count_subscribers(REPLAY) >= 2, 60.0)
        client.spin_until(lambda: False, 0.5)
        bridge = procs.start(
            "sim_bridge_node",
            {
                "episodes": 2,
                "env": json.dumps(FAST),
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
    params = {
        "mode": "offline",
        "bag": str(root / "killed"),
        "checkpoint_dir": str(out),
        "settings": json.dumps(SMALL),
        "offline_epochs": 2,
    }
    proc = subprocess.run(
        [sys.executable, "-m", "agrl_ros.nodes.trainer_node", *ros_args(params, NS)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "cut short" in proc.stdout + proc.stderr
    (checkpoint,) = [p for p in out.glob("agrl_lane-change_*.pt") if not p.name.endswith(".state.pt")]
    ck = load_checkpoint(checkpoint)
    steps = sum(e["steps"] for e in recorded["ends"])
    assert ck.extra["step_count"] == 2 * steps and ck.extra["update_count"] > 0


def test_attribute_every_recorded_state(recorded):
    """`agrl attribute`: the shipped policy (named by the bag's spec) over every recorded observation, in
    batches on the decision kernel; each state's relevance equals the slow explicit LRP-KAN loop's."""
    import torch

    from agrl_ros.attribution import lrp_reference
    from agrl_ros.checkpoint import shipped_policy_path

    root, steps = recorded["root"], sum(e["steps"] for e in recorded["ends"])
    out = root / "relevance.npz"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "agrl_ros.cli",
            "attribute",
            str(root / "full"),
            "--out",
            str(out),
            "--namespace",
            NS,
            "--batch",
            "7",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["states"] == steps and summary["rejected"] == 0 and summary["states_per_s"] > 0
    data = np.load(out)
    n, a, f = data["relevance"].shape
    assert (n, a, f) == (steps, 3, 36) and data["q"].shape == (n, a) and data["states"].shape == (n, f)
    assert list(data["episode"][[0, -1]]) == [0, 1] and (np.diff(data["bag_time_ns"]) >= 0).all()
    model = load_checkpoint(shipped_policy_path("lane-change")).model
    for i in range(0, n, max(1, n // 6)):  # the slow loop is slow: a spread of states, batch boundaries included
        slow = lrp_reference(model, torch.from_numpy(data["states"][i])).float().numpy()
        np.testing.assert_allclose(data["relevance"][i], slow, atol=2e-5, rtol=1e-4)


def test_attribute_says_what_is_missing_in_one_line(recorded):
    """A bag with neither spec nor observations (the killed recorder kept only replay): one line, exit 2."""
    from agrl_ros.checkpoint import shipped_policy_path

    root = recorded["root"]
    command = [
        sys.executable,
        "-m",
        "agrl_ros.cli",
        "attribute",
        str(root / "killed"),
        "--out",
        str(root / "x.npz"),
        "--namespace",
        NS,
    ]
    no_spec = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert no_spec.returncode == 2 and "pass --policy" in no_spec.stderr and "Traceback" not in no_spec.stderr
    policy = subprocess.run(
        [*command, "--policy", str(shipped_policy_path("lane-change"))], capture_output=True, text=True, timeout=120
    )
    assert policy.returncode == 2 and "Traceback" not in policy.stderr and not (root / "x.npz").exists()
    last = policy.stderr.strip().splitlines()[-1]  # before it, only read_bag's warning that the bag was cut short
    assert last.startswith("agrl attribute:") and "no usable" in last and REPLAY in last
