"""The online trainer's counts (issue 23, defects 1 and 2): a rejected row is counted once, as rejected, and
counts towards the run being complete, so a run whose last row is rejected still ends with a final checkpoint."""

from __future__ import annotations

import json

import numpy as np

from agrl_ros.checkpoint import load_checkpoint
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import StepKey, TransitionCodec, decode_json, encode_json

NS = "/t_counts"
SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8}
ROWS, BAD = 60, (30, 59)  # a bad row in the middle, and the run's last one


def test_a_rejected_last_row_still_ends_the_run_and_nothing_is_lost(tmp_path):
    codec, zeros = TransitionCodec(36, 3), np.zeros(36)
    with AgrlClient(NS, name="t_counts_client") as client, NodeProcesses() as procs:
        statuses = client.collect("trainer_status")
        trainer = procs.start(
            "trainer_node",
            {"checkpoint_dir": str(tmp_path), "settings": json.dumps(SMALL), "exit_when_done": True},
            namespace=NS,
        )
        replay, episode = publisher(client.node, "replay"), publisher(client.node, "episode")
        matched = lambda: replay.get_subscription_count() > 0 and episode.get_subscription_count() > 0  # noqa: E731
        assert client.spin_until(matched, 60.0), procs.log("trainer_node")
        client.spin_until(lambda: False, 0.3)
        for step in range(ROWS):
            msg = codec.encode_transition(StepKey(0, step, step, 0), zeros, 1, 0.1, zeros, step == ROWS - 1, False)
            if step in BAD:
                msg.data[4 + 36 + 1] = float("nan")  # the reward
            replay.publish(msg)
        episode.publish(encode_json({"event": "end", "episode": 0, "steps": ROWS}))
        episode.publish(encode_json({"event": "done", "episodes": 1}))
        code = procs.wait("trainer_node", 20.0)
        log = procs.log("trainer_node")
        assert code == 0 and trainer.returncode == 0, log[-3000:]
        assert client.spin_until(lambda: bool(statuses) and decode_json(statuses[-1])["rejected"] == 2, 5.0)
        status = decode_json(statuses[-1])
    assert status["rejected"] == 2 and status["lost"] == 0 and status["transitions"] == ROWS - 2, status
    assert "every actor is done and received: final checkpoint" in log
    (final,) = [p for p in tmp_path.glob("agrl_lane-change_*.pt") if not p.name.endswith(".state.pt")]
    assert load_checkpoint(final).extra["step_count"] == ROWS - 2
