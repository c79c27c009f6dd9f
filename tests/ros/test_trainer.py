"""Online training over ROS: the trainer learns from published transitions with the shared Agent, writes
checkpoints atomically and announces them; the decision node reloads them, refuses a bad one, and a killed
trainer leaves its checkpoints readable."""

from __future__ import annotations

import json
import signal
import time

import pytest

from agrl_ros.checkpoint import load_checkpoint
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import TOPICS, ObservationCodec, StepKey, checkpoint_payload, decode_json, encode_json

NS = "/t_train"
FAST = {"road_engine": "fast", "duration": 8, "vehicles_count": 20}
SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8}


def _policies(store):
    return [decode_json(m) for m in store]


@pytest.fixture(scope="module")
def online(tmp_path_factory):
    ckdir = tmp_path_factory.mktemp("online")
    with AgrlClient(NS, name="t_train_client") as client, NodeProcesses() as procs:
        policy = client.collect("policy")
        announced = client.collect("checkpoint")
        decider = procs.start("decision_node", {"checkpoint_dirs": [str(ckdir)]}, namespace=NS)
        trainer = procs.start(
            "trainer_node",
            {"checkpoint_dir": str(ckdir), "checkpoint_every": 10, "settings": json.dumps(SMALL)},
            namespace=NS,
        )
        replay = TOPICS["replay"].name(NS)
        assert client.spin_until(lambda: client.node.count_subscribers(replay) > 0, 60.0), procs.log("trainer_node")
        client.spin_until(lambda: False, 0.5)
        bridge = procs.start(
            "sim_bridge_node",
            {
                "episodes": 0,
                "max_steps": 20,
                "env": json.dumps(FAST),
                "wait_for_subscribers": ["episode:2", "replay"],  # the trainer's and this client's
            },
            namespace=NS,
        )
        ends = client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        # the trainer announces a final checkpoint once the bridge is done and every transition is in: wait for
        # the decision node to run it, so that no announcement of the tests below races it (depth 1: the latest wins)
        final = f"agrl_lane-change_{sum(e['steps'] for e in ends):08d}.pt"
        client.spin_until(lambda: any(p["path"].endswith(final) for p in _policies(policy)), 20.0)
        yield {
            "client": client,
            "procs": procs,
            "decider": decider,
            "trainer": trainer,
            "ends": ends,
            "policy": policy,
            "announced": announced,
            "dir": ckdir,
        }


def test_trainer_learns_and_decision_node_reloads(online):
    steps = sum(e["steps"] for e in online["ends"])
    assert steps >= 10, "too few transitions for a checkpoint"
    announced = [decode_json(m) for m in online["announced"]]
    assert announced, online["procs"].log("trainer_node")[-3000:]
    last = load_checkpoint(announced[-1]["path"])
    assert last.method == "agrl" and last.extra["update_count"] > 0  # it learned, not only stored
    assert last.extra["step_count"] == announced[-1]["step"]
    paths = [p["path"] for p in _policies(online["policy"])]
    assert any(str(online["dir"]) in p for p in paths), online["procs"].log("decision_node")[-3000:]
    assert "reloaded policy" in online["procs"].log("decision_node")


def test_bad_checkpoint_keeps_the_old_policy(online, tmp_path):
    client, procs = online["client"], online["procs"]
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    before = len(online["policy"])
    announcement = encode_json(checkpoint_payload(str(bad), 1, "lane-change", "agrl"))
    publisher(client.node, "checkpoint").publish(announcement)
    assert client.spin_until(lambda: "keeping the current policy" in procs.log("decision_node"), 15.0)
    client.spin_until(lambda: False, 0.3)
    # the corrupt file is never the policy in use (the trainer may still announce its own last checkpoint)
    assert all(str(bad) not in p["path"] for p in _policies(online["policy"])[before:])
    # and it still decides
    maneuvers = client.collect("maneuver")
    pub = publisher(client.node, "observation")
    client.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
    assert client.wait_for_publishers(["maneuver"], 10.0)
    client.spin_until(lambda: False, 0.3)
    pub.publish(ObservationCodec(36).encode(StepKey(7, 0, 0, 0), [0.0] * 36))
    assert client.spin_until(lambda: len(maneuvers) > 0, 10.0)
    assert online["decider"].poll() is None


def test_killed_trainer_keeps_its_checkpoints(online):
    trainer = online["trainer"]
    trainer.send_signal(signal.SIGKILL)
    trainer.wait(10)
    time.sleep(0.1)
    files = sorted(online["dir"].glob("agrl_lane-change_*.pt"))
    files = [f for f in files if not f.name.endswith((".state.pt",))]
    assert files
    for f in files:
        load_checkpoint(f)  # every one complete (atomic rename), none half-written
    assert not list(online["dir"].glob(".*.tmp"))
