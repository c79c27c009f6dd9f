"""`agrl soak`, short: the closed loop with an online trainer and a recorder while the decision node, trainer and
recorder are SIGKILLed and restarted and observations are perturbed (issue 23). The 30-minute figures are in
docs/ros.md; here a few faults must leave no unexplained signal exit, no unloadable checkpoint, no transition
the trainer had persisted missing after its restart, and no lost transition."""

from __future__ import annotations

import json
import subprocess
import sys


def test_a_short_soak_meets_its_targets(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "soak", "--minutes", "0.2", "--kill-every", "2", "--seed", "2"]
        + ["--checkpoint-every", "50"]  # 12 s on a loaded machine can be ~100 decisions in one trainer's life
        + ["--json", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert report["faults"] >= 1 and report["steps_published"] > 0, report
    assert report["signal_exits"] == [] and report["checkpoints_unloadable"] == 0, report
    assert report["persisted_lost"] == 0 and report["transitions_lost"] == 0, report
    # 0, or the signal the soak sent: -9, or -2 for a node stopped by SIGINT while still importing (it then dies
    # by SIGINT's default action, agrl_ros/nodes/__init__.py); signal_exits holds any signal it was not sent
    assert all(code in (0, -9, -2) for code in report["exit_codes"].values()), report
    assert report["decisions_answered"] > 0 and report["checkpoints_written"] > 0, report
    # the loop hands transitions to the replay Outbox and never waits for a replay reader
    assert report["replay_backpressure_s_max"] == 0.0 and report["replay_queued_max"] >= 1, report
    # the loop never stops longer than the bridge's timeout (+ an env.step's slack): it makes no DDS call of its own
    assert not report["stalled"] and report["slow_steps"] == [], report
