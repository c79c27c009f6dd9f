"""Signed replay (issue 23, who may change the policy): with a fleet key the bridge signs every transition (the
HMACs travel in its "end" event) and its episode events, and the trainer learns only from rows whose HMAC
matches; a forged row is rejected and counted, and so is a row its end event does not sign; an unsigned event is
ignored and counted. Real trainer and bridge processes."""

from __future__ import annotations

import json

import numpy as np

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher, transition_hmac
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import StepKey, TransitionCodec, announcement_hmac, decode_json, encode_json

SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8}
KEY = b"a fleet key of at least 16 bytes"


def _trainer(procs, tmp_path, ns, key_file):
    params = {"checkpoint_dir": str(tmp_path), "settings": json.dumps(SMALL), "exit_when_done": True}
    return procs.start("trainer_node", {**params, "fleet_key_file": str(key_file)}, namespace=ns)


def test_forged_and_unsigned_rows_are_rejected_and_signed_ones_learned(tmp_path):
    ns, key_file = "/t_signed", tmp_path / "fleet.key"
    key_file.write_bytes(KEY)
    codec, zeros = TransitionCodec(36, 3), np.zeros(36)

    def event(payload, key=KEY):
        return encode_json({**payload, "hmac": announcement_hmac(payload, key)})

    def row(episode, step, reward=0.1):  # the codec reuses one message: publish (or sign) it before the next
        return codec.encode_transition(StepKey(episode, step, step, 0), zeros, 1, reward, zeros, False, False)

    with AgrlClient(ns, name="t_signed_client") as client, NodeProcesses() as procs:
        statuses = client.collect("trainer_status")
        _trainer(procs, tmp_path, ns, key_file)
        replay, episode = publisher(client.node, "replay"), publisher(client.node, "episode")
        matched = lambda: replay.get_subscription_count() > 0 and episode.get_subscription_count() > 0  # noqa: E731
        assert client.spin_until(matched, 60.0), procs.log("trainer_node")
        client.spin_until(lambda: False, 0.3)
        # forged events: an end without HMACs (it would get episode 0 rejected) and an early done
        episode.publish(encode_json({"event": "end", "episode": 0, "steps": 20}))
        episode.publish(event({"event": "done", "episodes": 1}, key=b"not the fleet's key, 16+ bytes"))
        tags = []
        for step in range(20):
            if step == 7:
                replay.publish(row(0, 7, reward=5.0))  # a forged copy, ahead of the bridge's own row 7
            msg = row(0, step)
            tags.append(transition_hmac(KEY, msg))
            replay.publish(msg)
        client.spin_until(lambda: False, 0.5)  # the forged done did not end the run
        assert procs.procs["trainer_node"].poll() is None, procs.log("trainer_node")[-3000:]
        episode.publish(event({"event": "end", "episode": 0, "steps": 20, "replay_hmac": tags}))
        for step in range(10):  # an episode its (signed) end event does not sign
            replay.publish(row(1, step))
        episode.publish(event({"event": "end", "episode": 1, "steps": 10}))
        episode.publish(event({"event": "done", "episodes": 2}))
        assert procs.wait("trainer_node", 30.0) == 0, procs.log("trainer_node")[-3000:]
        assert client.spin_until(lambda: bool(statuses) and decode_json(statuses[-1])["rejected"] == 11, 5.0)
        status, log = decode_json(statuses[-1]), procs.log("trainer_node")
    assert status["transitions"] == 20 and status["rejected"] == 11 and status["lost"] == 0, status
    assert status["refused_events"] == 2, status
    assert "wrong signature (hmac) for episode 0 step 7" in log
    assert "unsigned: no HMAC for episode 1 step 0 in its end event" in log


def test_a_signing_bridge_and_a_verifying_trainer_lose_nothing(tmp_path):
    ns, key_file = "/t_signed_loop", tmp_path / "fleet.key"
    key_file.write_bytes(KEY)
    with AgrlClient(ns, name="t_signed_loop_client") as client, NodeProcesses() as procs:
        statuses = client.collect("trainer_status")
        _trainer(procs, tmp_path, ns, key_file)
        procs.start("decision_node", {}, namespace=ns)
        bridge = {"episodes": 1, "env": json.dumps({"road_engine": "fast", "duration": 20})}
        bridge |= {"wait_for_subscribers": ["replay", "episode:2"], "fleet_key_file": str(key_file)}
        procs.start("sim_bridge_node", bridge, namespace=ns)
        ends = client.wait_done(180.0)
        assert procs.wait("trainer_node", 60.0) == 0, procs.log("trainer_node")[-3000:]
        client.spin_until(lambda: False, 0.5)
        status = decode_json(statuses[-1])
    assert len(ends[0]["replay_hmac"]) == ends[0]["steps"] > 0
    assert status["transitions"] == ends[0]["steps"] and status["rejected"] == 0 and status["lost"] == 0, status
