"""The scenarios' Gymnasium ids, registered with their episode length and the paper's R_th.

``spec.max_episode_steps`` is the number of decisions an episode lasts when nothing ends it first
(``duration`` × ``policy_frequency``, counted the way the env counts its time), and ``spec.reward_threshold`` is
Table 3's R_th (``agrl_ros.hyperparams.CONVERGENCE``, the one home of the paper's settings): the return whose
W-episode moving average counts as converged.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

SCENARIOS = {"lane-change": "agrl/LaneChange-v1", "yielding": "agrl/Yielding-v1", "merging": "agrl/Merging-v1"}
ENTRY_POINTS = {
    "agrl/LaneChange-v1": "sim_bridge.scenarios:LaneChangeEnv",
    "agrl/Yielding-v1": "sim_bridge.scenarios:YieldingEnv",
    "agrl/Merging-v1": "sim_bridge.scenarios:MergingEnv",
}


def episode_decisions(config: dict[str, Any]) -> int:
    """Decisions of an episode that neither crashes nor fails: the steps until ``time >= duration``, with ``time``
    advanced by ``1 / policy_frequency`` per step in floating point exactly as the env does (sim_bridge.base), so
    that the TimeLimit wrapper truncates on the same step as the env itself."""
    time, steps, period = 0.0, 0, 1.0 / config["policy_frequency"]
    while not time >= config["duration"]:
        time += period
        steps += 1
    return steps


def register_envs() -> None:
    """Register the three ids (once; a second call changes nothing)."""
    from agrl_ros.hyperparams import CONVERGENCE
    from sim_bridge.config import default_config

    for scenario, env_id in SCENARIOS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=ENTRY_POINTS[env_id],
                max_episode_steps=episode_decisions(default_config(scenario)),
                reward_threshold=CONVERGENCE[scenario].threshold,
            )
