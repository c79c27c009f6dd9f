"""The report's parts have one home each, and evaluation's rollouts reset with the one episode-seed helper.

Both rollouts are compared with an explicit loop written here against the env itself.
"""

from __future__ import annotations

import numpy as np
import torch

import sim_bridge
from agrl_ros import report
from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
from agrl_ros.evaluation import run_episodes, state_after
from agrl_ros.report import plots, runs, stats, tables
from agrl_ros.seeds import held_out_seed
from sim_bridge.metrics import EpisodeMetrics

ENV = {"road_engine": "fast", "duration": 6}


def test_each_part_has_its_module() -> None:
    assert report.convergence_episode is stats.convergence_episode and report.find_runs is runs.find_runs
    assert report.training_table is tables.training_table and report.plot_learning_curves is plots.plot_learning_curves
    assert not hasattr(report, "state_after")  # the env rollout is evaluation's


def test_test_episodes_reset_with_held_out_seeds() -> None:
    rows = run_episodes("keep", "lane-change", 2, seed=3, env_config=ENV)
    env = sim_bridge.make("lane-change", **ENV)
    for episode, row in enumerate(rows):
        env.reset(seed=held_out_seed(3, episode))
        metrics, done = EpisodeMetrics(), False
        while not done:
            _, reward, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
            metrics.add(reward, info)
            done = terminated or truncated
        assert {"episode": episode, **metrics.summary()} == row
    env.close()


def test_state_after_is_the_greedy_rollout() -> None:
    ckpt = load_checkpoint(shipped_policy_path("lane-change"))
    env = sim_bridge.make("lane-change", **ENV)
    obs, _ = env.reset(seed=7)
    for _ in range(3):
        with torch.no_grad():
            obs = env.step(int(ckpt.model(torch.as_tensor(obs)[None]).argmax()))[0]
    env.close()
    assert np.array_equal(state_after(ckpt, 7, 3, ENV), obs)
