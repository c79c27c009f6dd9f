"""The in-process training loop: one scenario env, one agent, one gradient step per decision.

A run directory holds ``run.json`` (what was run), ``episodes.csv`` (one row per episode), ``tb/``
(TensorBoard scalars), and ``last.pt`` with ``last.state.pt`` and ``last.replay.npz`` beside it (the
policy, the learner state and the replay buffer), rewritten every ``checkpoint_every`` episodes and at the
end. ``resume=True`` picks the run up at its last checkpoint: CSV rows written after it are dropped and
those episodes are replayed, so a resumed run reproduces an uninterrupted one episode for episode.

Episode e is reset with seed ``seed·1_000_003 + e``, so episodes are reproducible and resumable.
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agrl_ros.agents import Agent, build_agent
from agrl_ros.hyperparams import scenario_config

CSV_COLUMNS = (
    "episode",
    "return",
    "success",
    "collision",
    "avg_speed",
    "safety_cost",
    "comfort_cost",
    "merge_cost",
    "steps",
    "epsilon",
    "wall_s",
    "total_steps",
    "updates",
    "explored",
    "loss",
    "lane_changes",
)
LAST = "last.pt"


def episode_seed(seed: int, episode: int) -> int:
    return seed * 1_000_003 + episode


def make_env(scenario: str, env_config: dict[str, Any] | None = None):  # -> gym.Env
    import sim_bridge  # late: agrl_ros must import without the scenarios (e.g. the decision node)

    return sim_bridge.make(scenario, **(env_config or {}))


def loop_env(scenario: str, env_config: dict[str, Any] | None = None):  # -> sim_bridge.vector.EpisodeEnvs
    """The loop's env: in-process and, with a second core, a copy in a child process (``EpisodeEnvs``).

    On the child's episodes the update runs while the env steps; results are the same on either copy.
    ``AGRL_ENV_PROCESS=0`` keeps only the in-process env, ``=1`` only the child (where fork exists), ``auto``
    (default) both, each episode on whichever has been faster lately. No child inside a daemonic process
    (it may not have children) or where fork is missing.
    """
    import multiprocessing as mp
    import sys

    from sim_bridge.vector import EpisodeEnvs

    setting = os.environ.get("AGRL_ENV_PROCESS", "auto")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    can_fork = sys.platform.startswith("linux") and not mp.current_process().daemon
    apart = can_fork and (setting == "1" or (setting == "auto" and cores >= 2))
    try:
        return EpisodeEnvs(scenario, env_config or {}, local=not (apart and setting == "1"), apart=apart)
    except (OSError, RuntimeError) as exc:  # e.g. no process left to fork: the in-process env does the same
        print(f"training: env process unavailable ({exc}); stepping the env in-process", file=sys.stderr)
        return EpisodeEnvs(scenario, env_config or {}, apart=False)


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def train(
    scenario: str,
    method: str,
    seed: int,
    out: str | os.PathLike,
    episodes: int | None = None,
    prior: str | os.PathLike | None = None,
    resume: bool = False,
    env_config: dict[str, Any] | None = None,
    checkpoint_every: int = 10,
    max_steps: int | None = None,
    progress: bool = True,
    tensorboard: bool = True,
    **overrides: Any,
) -> dict[str, Any]:
    """Train ``method`` on ``scenario`` for ``episodes`` (Table 2's count by default); returns a summary.

    ``max_steps`` also ends the run after the episode in which the agent's decision count reaches it: a
    budget equal in samples for every method when the machine cannot afford Table 2's episode count.
    """
    torch.set_num_threads(1)  # two runs share two cores; batch-256 updates of these nets gain little from more
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = int(episodes if episodes is not None else scenario_config(scenario).episodes)
    csv_path, last = out / "episodes.csv", out / LAST
    meta = {
        "scenario": scenario,
        "method": method,
        "seed": seed,
        "episodes": episodes,
        "max_steps": max_steps,
        "prior": str(prior) if prior else None,
        "env_config": env_config or {},
        "overrides": overrides,
    }

    envs = loop_env(scenario, env_config)
    if resume and last.exists():
        agent = Agent.load(last)
        extra = agent_extra(last)
        done, wall_offset = int(extra.get("episodes_done", 0)), float(extra.get("wall_s", 0.0))
        rows: list[dict[str, Any]] = [r for r in _read_rows(csv_path) if int(r["episode"]) < done]
        if (agent.scenario, agent.method) != (scenario, method):
            raise ValueError(f"{last} is a {agent.method} run on {agent.scenario}, not {method} on {scenario}")
    else:
        features, actions = env_names(envs)
        agent = build_agent(method, features, actions, scenario, seed, prior=prior, **overrides)
        done, wall_offset, rows = 0, 0.0, []
    (out / "run.json").write_text(json.dumps(meta, indent=2) + "\n")
    _write_rows(csv_path, rows)

    writer = None
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=done)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, initial=done, desc=f"{method} {scenario} s{seed}", unit="ep", dynamic_ncols=True)
    start = time.perf_counter()
    from sim_bridge.metrics import EpisodeMetrics

    try:
        for episode in range(done, episodes):
            if max_steps is not None and agent.step_count >= max_steps:
                break
            env, env_apart = envs.pick(overlap=agent.can_overlap_learning())
            episode_start = time.perf_counter()
            obs, _ = env.reset(seed=episode_seed(seed, episode))
            metrics, losses, explored, epsilon = EpisodeMetrics(), [], 0, agent.epsilon
            while True:
                decision = agent.act(obs, explore=True)
                # The update after this decision reads slots drawn now. If none is the one this transition will
                # fill, it does not need the env's answer: it runs while the env process steps. Same order of
                # random draws and the same arithmetic as step, observe, learn; only the wall clock differs.
                # Otherwise its online pass (Q(s, a) of the batch) still can: only r, s' and done are missing.
                slots = agent.plan_learn()
                stats = None
                if env_apart and slots is not None:
                    env.step_async(decision.action)
                    early_q = None
                    if agent.learns_without_next(slots):
                        stats = agent.learn(slots)
                    else:
                        early_q = agent.online_q(slots, obs, decision.action)
                    next_obs, reward, terminated, truncated, info = env.step_wait()
                    agent.observe(obs, decision.action, reward, next_obs, terminated, truncated)
                    if early_q is not None:
                        stats = agent.learn(slots, online_q=early_q)
                else:
                    next_obs, reward, terminated, truncated, info = env.step(decision.action)
                    agent.observe(obs, decision.action, reward, next_obs, terminated, truncated)
                    if slots is not None:
                        stats = agent.learn(slots)
                if stats is not None:
                    losses.append(stats["loss"])
                metrics.add(reward, info)
                explored += decision.explored
                obs = next_obs
                if terminated or truncated:
                    break
            envs.record(env_apart, time.perf_counter() - episode_start, metrics.steps)
            summary = metrics.summary()
            row = {key: summary[key] for key in CSV_COLUMNS if key in summary}
            wall = round(wall_offset + time.perf_counter() - start, 2)
            row.update(
                episode=episode,
                epsilon=round(epsilon, 5),
                wall_s=wall,
                total_steps=agent.step_count,
                updates=agent.update_count,
                explored=explored,
                loss=round(float(np.mean(losses)), 6) if losses else "",
            )
            row["success"], row["collision"] = int(row["success"]), int(row["collision"])
            rows.append(row)
            with csv_path.open("a", newline="") as f:
                csv.DictWriter(f, CSV_COLUMNS).writerow(row)
            if writer is not None:
                for key in (
                    "return",
                    "success",
                    "collision",
                    "avg_speed",
                    "safety_cost",
                    "comfort_cost",
                    "merge_cost",
                    "steps",
                    "epsilon",
                    "explored",
                ):
                    writer.add_scalar(f"episode/{key}", float(row[key]), episode)
                if losses:
                    writer.add_scalar("learner/td_loss", float(np.mean(losses)), episode)
            if bar is not None:
                bar.update(1)
                collided = sum(int(r["collision"]) for r in rows)
                bar.set_postfix(ret=f"{row['return']:.1f}", eps=f"{epsilon:.2f}", col=collided)
            budget_spent = max_steps is not None and agent.step_count >= max_steps
            if (episode + 1) % checkpoint_every == 0 or episode + 1 == episodes or budget_spent:
                agent.save(last, extra={"episodes_done": episode + 1, "wall_s": row["wall_s"]})
    finally:
        envs.close()
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    collisions = sum(int(r["collision"]) for r in rows)
    return {
        "out": str(out),
        "episodes": len(rows),
        "collisions": collisions,
        "checkpoint": str(last),
        "steps": agent.step_count,
        "updates": agent.update_count,
    }


def agent_extra(path: Path) -> dict[str, Any]:
    from agrl_ros.checkpoint import load_checkpoint

    return load_checkpoint(path).extra


def env_names(env: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Feature and action names of a scenario env (the env is their one source)."""
    return tuple(env.unwrapped.feature_names), tuple(env.unwrapped.action_names)
