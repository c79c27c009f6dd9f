"""Greedy test episodes and the paper's test metrics (Tables 8-10), and the greedy rollouts the report needs.

Test episodes are reset with ``agrl_ros.seeds.held_out_seed`` (never a training episode's seed), take the greedy
action (ε = 0) and do not learn; ``split="validation"`` runs ``validation_seed``'s episodes instead (for tuning).
With ``supervisor="monitor"`` or ``"enforce"`` every maneuver is checked by ``agrl_ros.supervisor`` (enforce
sends its replacement) and each row counts the vetoes. Per method the paper reports the mean and std over
episodes of the cumulative reward, the success rate, the average speed and the safety, comfort and merge-speed
costs; ``summarise`` computes them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from agrl_ros.seeds import SPLITS

METRIC_KEYS = ("return", "success", "collision", "avg_speed", "safety_cost", "comfort_cost", "merge_cost", "steps")


def greedy_policy(model: nn.Module) -> Callable[[np.ndarray], int]:
    """argmax_a Q(s, a) of a torch Q-network, one observation at a time."""
    model.eval()

    def act(obs: np.ndarray) -> int:
        with torch.inference_mode():
            return int(model(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)).argmax())

    return act


def q_function(model: nn.Module) -> Callable[[np.ndarray], np.ndarray]:
    """Q(s, ·) of a torch Q-network as a NumPy vector, one observation at a time."""
    model.eval()

    def q(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].numpy()

    return q


def run_episodes(
    policy: nn.Module | Callable[[np.ndarray], int] | str,
    scenario: str,
    episodes: int,
    seed: int = 0,
    env_config: dict[str, Any] | None = None,
    progress: bool = False,
    supervisor: str = "off",
    split: str = "test",
    first_episode: int = 0,
) -> list[dict[str, Any]]:
    """Episodes ``first_episode`` .. ``first_episode + episodes - 1`` of ``split``; one metrics row each
    (sim_bridge.metrics.EpisodeMetrics, plus ``episode`` and, when supervised, ``vetoes``, ``vetoes_by_rule`` and
    ``no_lane``: lane changes into no lane, which the ego ignores, that passed as lane keep and are no vetoes).

    ``policy``: a Q-network (greedy), a callable obs → action, or a reference policy's name
    (``sim_bridge.reference``: keep, random, expert). A supervisor ranks a Q-network's replacements by its
    Q-values and a callable's by the supervisor's fixed safe order.
    """
    from agrl_ros.training import make_env
    from sim_bridge.metrics import EpisodeMetrics
    from sim_bridge.reference import make_policy

    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    reset_seed = SPLITS[split]
    env = make_env(scenario, env_config)
    q_of = None
    if isinstance(policy, str):
        act = make_policy(policy, env, seed)
    elif isinstance(policy, nn.Module):
        act, q_of = greedy_policy(policy), q_function(policy)
    else:
        act = policy
    check = None
    if supervisor != "off":
        from agrl_ros.supervisor import Supervisor

        check = Supervisor.from_config(scenario, env.unwrapped.config, supervisor).check
    rows = []
    iterator = range(first_episode, first_episode + episodes)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"eval {scenario}", unit="ep")
    try:
        for episode in iterator:
            obs, _ = env.reset(seed=reset_seed(seed, episode))
            metrics = EpisodeMetrics()
            vetoes: dict[str, int] = {}
            no_lane = 0
            while True:
                if check is None:
                    action = act(obs)
                else:
                    q = q_of(obs) if q_of is not None else None
                    verdict = check(obs, q, None if q is not None else act(obs))
                    action = verdict.action
                    if verdict.vetoed:
                        vetoes[verdict.rule] = vetoes.get(verdict.rule, 0) + 1
                    elif verdict.no_lane:
                        no_lane += 1
                obs, reward, terminated, truncated, info = env.step(action)
                metrics.add(reward, info)
                if terminated or truncated:
                    break
            row = {"episode": episode, **metrics.summary()}
            if check is not None:
                row |= {"vetoes": sum(vetoes.values()), "vetoes_by_rule": vetoes, "no_lane": no_lane}
            rows.append(row)
    finally:
        env.close()
    return rows


def supervisor_summary(rows: Sequence[dict[str, Any]], mode: str) -> dict[str, Any]:
    """Vetoes over all episodes: the count, per 1,000 decisions, by rule, the lane changes into no lane that
    passed as lane keep (``no_lane``, no vetoes), and the collisions beside them."""
    decisions = sum(int(r["steps"]) for r in rows)
    vetoes = sum(int(r.get("vetoes", 0)) for r in rows)
    by_rule: dict[str, int] = {}
    for r in rows:
        for rule, n in r.get("vetoes_by_rule", {}).items():
            by_rule[rule] = by_rule.get(rule, 0) + int(n)
    return {
        "mode": mode,
        "decisions": decisions,
        "vetoes": vetoes,
        "vetoes_per_1000": 1000.0 * vetoes / decisions if decisions else float("nan"),
        "vetoes_by_rule": dict(sorted(by_rule.items())),
        "no_lane": sum(int(r.get("no_lane", 0)) for r in rows),
        "collisions": sum(int(bool(r["collision"])) for r in rows),
    }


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
    path,
    episodes: int,
    seed: int = 0,
    env_config: dict[str, Any] | None = None,
    progress: bool = False,
    supervisor: str = "off",
    split: str = "test",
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
    rows = run_episodes(ckpt.model, ckpt.scenario, episodes, seed, env_config, progress, supervisor, split)
    result = {
        "checkpoint": str(path),
        "scenario": ckpt.scenario,
        "method": ckpt.method,
        "split": split,
        "episodes": episodes,
        "env_config": env_config or {},
        "metrics": summarise(rows),
        "per_episode": rows,
    }
    return _with_supervisor(result, rows, supervisor)


def evaluate_reference(
    policy: str,
    scenario: str,
    episodes: int,
    seed: int = 0,
    env_config: dict[str, Any] | None = None,
    progress: bool = False,
    supervisor: str = "off",
) -> dict[str, Any]:
    """A reference policy (keep, random, expert) on the same held-out episodes, in ``evaluate_checkpoint``'s format."""
    rows = run_episodes(policy, scenario, episodes, seed, env_config, progress, supervisor)
    result = {
        "policy": policy,
        "scenario": scenario,
        "method": policy,
        "episodes": episodes,
        "seed": seed,
        "env_config": env_config or {},
        "metrics": summarise(rows),
        "per_episode": rows,
    }
    return _with_supervisor(result, rows, supervisor)


def _with_supervisor(result: dict[str, Any], rows: Sequence[dict[str, Any]], mode: str) -> dict[str, Any]:
    """An unsupervised result stays as it was; a supervised one says what the supervisor did."""
    if mode != "off":
        result["supervisor"] = supervisor_summary(rows, mode)
    return result
