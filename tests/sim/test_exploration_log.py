"""The exploration log (issue 20's diagnostics): one row per exploratory decision, consistent with the CSV,
kept exactly across a resume, and summarised by ``agrl explore-stats``."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from agrl_ros.diagnostics import action_entropy_bits, exploration_stats
from agrl_ros.training import train

SMALL = {"buffer_size": 2_000, "batch_size": 16, "learning_starts": 16}
ENV = {"road_engine": "fast"}


def _train(out, episodes, resume=False):
    train(
        "lane-change",
        "agrl-uniform-pa",
        0,
        out,
        episodes=episodes,
        env_config=ENV,
        resume=resume,
        checkpoint_every=2,
        progress=False,
        tensorboard=False,
        **SMALL,
    )


def test_entropy_of_actions():
    assert action_entropy_bits(np.array([1, 1, 1]), 3) == 0.0
    assert action_entropy_bits(np.array([0, 1, 2, 0, 1, 2]), 3) == pytest.approx(np.log2(3))


def test_rows_match_the_csv_and_survive_a_resume(tmp_path):
    whole = tmp_path / "whole"
    _train(whole, 4)
    with open(whole / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with np.load(whole / "exploration.npz") as data:
        log = {k: data[k] for k in data.files}
    assert len(log["action"]) == sum(int(r["explored"]) for r in rows) > 0
    assert log["attribution_change"].shape == (len(log["action"]), 3)  # AGRL computes D_a on exploratory steps
    assert np.isfinite(log["attribution_change"]).all()
    per_episode_greedy = np.bincount(log["episode"], weights=log["action"] == log["greedy"], minlength=len(rows))
    assert per_episode_greedy.tolist() == [int(r["explored_greedy"]) for r in rows]
    # the agent's exploratory pick is argmax_a D_a (ties aside): the log says what drove it
    picked = log["attribution_change"][np.arange(len(log["action"])), log["action"]]
    assert (picked >= log["attribution_change"].max(1) - 1e-6).all()
    assert log["collided"].sum() == sum(int(r["collision_explored"]) for r in rows)

    parts = tmp_path / "parts"
    _train(parts, 2)
    _train(parts, 4, resume=True)
    with np.load(parts / "exploration.npz") as data:
        for key, value in log.items():
            np.testing.assert_array_equal(data[key], value, err_msg=key)


@pytest.mark.processes
def test_explore_stats_command(tmp_path):
    run = tmp_path / "run"
    _train(run, 3)
    done = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "explore-stats", str(run), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    stats = json.loads(done.stdout)
    assert stats == json.loads(json.dumps(exploration_stats(run)))
    assert 0 <= stats["entropy_bits"] <= stats["max_entropy_bits"] and stats["explored"] > 0
    missing = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "explore-stats", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
