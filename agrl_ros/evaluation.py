"""Greedy test episodes and the paper's test metrics (Tables 8-10), and the greedy rollouts the report needs.

Test episodes are reset with ``agrl_ros.seeds.held_out_seed`` (never a training episode's seed), take the greedy
action (ε = 0) and do not learn. Per method the paper reports the mean and std over episodes of the cumulative
reward, the success rate, the average speed and the safety, comfort and merge-speed costs; ``summarise`` computes
them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from agrl_ros.seeds import held_out_seed

METRIC_KEYS = ("return", "success", "collision", "avg_speed", "safety_cost", "comfort_cost", "merge_cost", "steps")


def greedy_policy(model: nn.Module) -> Callable[[np.ndarray], int]:
    """argmax_a Q(s, a) of a torch Q-network, one observation at a time."""
    model.eval()

    def act(obs: np.ndarray) -> int:
        with torch.inference_mode():
            return int(model(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)).argmax())

    return act


def run_episodes(
    policy: nn.Module | Callable[[np.ndarray], int] | str,
    scenario: str,
    episodes: int,
    seed: int = 0,
    env_config: dict[str, Any] | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """``episodes`` test episodes; one metrics row each (sim_bridge.metrics.EpisodeMetrics).

    ``policy``: a Q-network (greedy), a callable obs → action, or a reference policy's name
    (``sim_bridge.reference``: keep, random, expert).
    """
    from agrl_ros.training import make_env
    from sim_bridge.metrics import EpisodeMetrics
    from sim_bridge.reference import make_policy

    env = make_env(scenario, env_config)
    if isinstance(policy, str):
        act = make_policy(policy, env, seed)
    elif isinstance(policy, nn.Module):
        act = greedy_policy(policy)
    else:
        act = policy
    rows = []
    iterator = range(episodes)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"eval {scenario}", unit="ep")
    try:
        for episode in iterator:
            obs, _ = env.reset(seed=held_out_seed(seed, episode))
            metrics = EpisodeMetrics()
            while True:
                obs, reward, terminated, truncated, info = env.step(act(obs))
                metrics.add(reward, info)
                if terminated or truncated:
                    break
            rows.append(metrics.summary())
    finally:
        env.close()
    return rows


def state_after(checkpoint: Any, reset_seed: int, steps: int, env_config: dict[str, Any] | None = None) -> np.ndarray:
    """The observation after ``steps`` greedy decisions of ``checkpoint``'s policy from the reset with ``reset_seed``
    (or the last one before its episode ended): the state a Fig. 9-style heatmap explains."""
    from agrl_ros.training import make_env

    act = greedy_policy(checkpoint.model)
    env = make_env(checkpoint.scenario, env_config)
    try:
        obs, _ = env.reset(seed=reset_seed)
        for _ in range(steps):
            next_obs, _, terminated, truncated, _ = env.step(act(obs))
            if terminated or truncated:
                break
            obs = next_obs
    finally:
        env.close()
    return obs


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and std over episodes of every test metric; success is reported as a rate in [0, 1]."""
    out = {}
    for key in METRIC_KEYS:
        values = np.array([float(r[key]) for r in rows], dtype=np.float64)
        out[key] = (
            {"mean": float(values.mean()), "std": float(values.std())}
            if len(values)
            else {"mean": float("nan"), "std": float("nan")}
        )
    out["episodes"] = {"mean": float(len(rows)), "std": 0.0}
    return out


def evaluate_checkpoint(
    path, episodes: int, seed: int = 0, env_config: dict[str, Any] | None = None, progress: bool = False
) -> dict[str, Any]:
    from agrl_ros.checkpoint import CheckpointError, load_checkpoint
    from agrl_ros.training import env_names, make_env

    ckpt = load_checkpoint(path)
    env = make_env(ckpt.scenario, env_config)
    features, actions = env_names(env)
    env.close()
    if (tuple(ckpt.feature_names), tuple(ckpt.action_names)) != (features, actions):
        raise CheckpointError(
            f"{path}: its {len(ckpt.feature_names)} features and {len(ckpt.action_names)} actions "
            f"are not those of {ckpt.scenario} ({len(features)}, {len(actions)})"
        )
    rows = run_episodes(ckpt.model, ckpt.scenario, episodes, seed, env_config, progress)
    return {
        "checkpoint": str(path),
        "scenario": ckpt.scenario,
        "method": ckpt.method,
        "episodes": episodes,
        "env_config": env_config or {},
        "metrics": summarise(rows),
        "per_episode": rows,
    }


def evaluate_reference(
    policy: str,
    scenario: str,
    episodes: int,
    seed: int = 0,
    env_config: dict[str, Any] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """A reference policy (keep, random, expert) on the same held-out episodes, in ``evaluate_checkpoint``'s format."""
    rows = run_episodes(policy, scenario, episodes, seed, env_config, progress)
    return {
        "policy": policy,
        "scenario": scenario,
        "method": policy,
        "episodes": episodes,
        "seed": seed,
        "env_config": env_config or {},
        "metrics": summarise(rows),
        "per_episode": rows,
    }
