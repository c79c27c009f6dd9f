"""The in-process training loop: one scenario env, one agent, one gradient step per decision.

A run directory holds ``run.json`` (what was run), ``episodes.csv`` (one row per episode), ``tb/``
(TensorBoard scalars), and ``last.pt`` with ``last.state.pt`` and ``last.replay.npz`` beside it (the
policy, the learner state and the replay buffer), rewritten every ``checkpoint_every`` episodes and at the
end. ``resume=True`` picks the run up at its last checkpoint: CSV rows written after it are dropped and
those episodes are replayed, so a resumed run reproduces an uninterrupted one episode for episode.

Episode e of run seed s is reset with ``seeds.episode_seed(s, e)``, so episodes are reproducible and resumable.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agrl_ros.agents import Agent, build_agent
from agrl_ros.hyperparams import scenario_config
from agrl_ros.run_log import CSV_COLUMNS, RunLog
from agrl_ros.seeds import episode_seed

LAST = "last.pt"
__all__ = ["CSV_COLUMNS", "LAST", "env_names", "make_env", "train"]


def make_env(scenario: str, env_config: dict[str, Any] | None = None):  # -> gym.Env
    import sim_bridge  # late: agrl_ros must import without the scenarios (e.g. the decision node)

    return sim_bridge.make(scenario, **(env_config or {}))


def episode_row(episode: int, summary: dict[str, Any], agent: Agent, epsilon: float, explored: int) -> dict:
    """One ``episodes.csv`` row from an episode's metrics and the agent's counters after it."""
    row = {key: summary[key] for key in CSV_COLUMNS if key in summary}
    row.update(
        episode=episode,
        epsilon=round(epsilon, 5),
        total_steps=agent.step_count,
        updates=agent.update_count,
        explored=explored,
        success=int(summary["success"]),
        collision=int(summary["collision"]),
    )
    return row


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
    variant: str | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Train ``method`` on ``scenario`` for ``episodes`` (Table 2's count by default); returns a summary.

    ``variant``: the name a grid gives this method with its settings (``agrl_ros.sweep``), written to run.json.

    ``max_steps`` also ends the run after the episode in which the agent's decision count reaches it: a
    budget equal in samples for every method when the machine cannot afford Table 2's episode count.
    """
    from agrl_ros.overlap import LearnerEnv, loop_env
    from sim_bridge.metrics import EpisodeMetrics

    torch.set_num_threads(1)  # two runs share two cores; batch-256 updates of these nets gain little from more
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = int(episodes if episodes is not None else scenario_config(scenario).episodes)
    last = out / LAST
    meta = run_meta(scenario, method, seed, episodes, max_steps, prior, env_config, overrides, variant)
    envs = loop_env(scenario, env_config)
    agent, done, wall_offset = start_agent(last if resume else None, scenario, method, seed, prior, envs, overrides)
    env = LearnerEnv(envs, agent)
    log = RunLog(out, meta, done, episodes, progress, tensorboard, desc=f"{method} {scenario} s{seed}")
    start = time.perf_counter()
    try:
        for episode in range(done, episodes):
            if max_steps is not None and agent.step_count >= max_steps:
                break
            obs, _ = env.reset(seed=episode_seed(seed, episode))
            metrics, losses, explored, epsilon = EpisodeMetrics(), [], 0, agent.epsilon
            terminated = truncated = False
            while not (terminated or truncated):
                decision = agent.act(obs, explore=True)
                log.decision(agent.step_count, episode, decision)
                obs, reward, terminated, truncated, info, stats = env.step(obs, decision.action)
                metrics.add(reward, info)
                explored += decision.explored
                if stats is not None:
                    losses.append(stats["loss"])
            row = episode_row(episode, metrics.summary(), agent, epsilon, explored)
            row["wall_s"] = round(wall_offset + time.perf_counter() - start, 2)
            row["loss"] = round(float(np.mean(losses)), 6) if losses else ""
            log.episode(row, float(np.mean(losses)) if losses else None)
            budget_spent = max_steps is not None and agent.step_count >= max_steps
            if (episode + 1) % checkpoint_every == 0 or episode + 1 == episodes or budget_spent:
                agent.save(last, extra={"episodes_done": episode + 1, "wall_s": row["wall_s"]})
                log.checkpoint()
    finally:
        env.close()
        log.close()
    warn_if_no_updates(agent)
    return run_summary(out, log, agent)


def run_meta(
    scenario: str,
    method: str,
    seed: int,
    episodes: int,
    max_steps: int | None,
    prior: Any,
    env_config: dict[str, Any] | None,
    overrides: dict[str, Any],
    variant: str | None = None,
) -> dict[str, Any]:
    """What ``run.json`` says was run (``agrl report`` and ``agrl sweep`` read it). A grid's variant of a method
    is reported under its own name: ``method`` is the variant's, ``variant_of`` the method trained."""
    meta = {
        "scenario": scenario,
        "method": variant or method,
        "seed": seed,
        "episodes": episodes,
        "max_steps": max_steps,
        "prior": str(prior) if prior else None,
        "env_config": env_config or {},
        "overrides": overrides,
    }
    if variant:
        meta["variant_of"] = method
    meta["code"] = [code_version()]
    return meta


def code_version() -> str:
    """The commit this package runs from, ``+dirty`` when its tracked files differ from it (``agrl report`` must
    never pool runs of different code unknowingly); the package version outside a git checkout."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", "agrl_ros", "sim_bridge"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"agrl_ros {version('agrl_ros')}"
        except PackageNotFoundError:
            return "unknown"
    return commit + ("+dirty" if dirty else "")


def run_summary(out: Path, log: RunLog, agent: Agent) -> dict[str, Any]:
    """What a finished (or stopped) run returns, and ``agrl train`` prints."""
    return {
        "out": str(out),
        "episodes": len(log.rows),
        "collisions": log.collisions,
        "checkpoint": str(out / LAST),
        "steps": agent.step_count,
        "updates": agent.update_count,
    }


def warn_if_no_updates(agent: Agent) -> None:
    """A run that ended before its first update learned nothing: say so, with what the first one needs."""
    if agent.update_count == 0:
        print(
            f"training: {agent.method} on {agent.scenario} (seed {agent.seed}) ended with 0 updates "
            f"({agent.step_count} decisions; updates start once the buffer holds "
            f"{max(agent.config.batch_size, agent.config.learning_starts)})",
            file=sys.stderr,
        )


def start_agent(
    last: Path | None, scenario: str, method: str, seed: int, prior: Any, env: Any, overrides: dict[str, Any]
) -> tuple[Agent, int, float]:
    """(agent, episodes done, wall seconds spent): resumed from ``last`` if it exists, else a fresh agent. A
    shielded agent is given the supervisor of ``env``'s config."""
    if last is not None and last.exists():
        agent = Agent.load(last)
        if (agent.scenario, agent.method) != (scenario, method):
            raise ValueError(f"{last} is a {agent.method} run on {agent.scenario}, not {method} on {scenario}")
        extra = agent_extra(last)
        done, wall = int(extra.get("episodes_done", 0)), float(extra.get("wall_s", 0.0))
    else:
        features, actions = env_names(env)
        agent, done, wall = build_agent(method, features, actions, scenario, seed, prior=prior, **overrides), 0, 0.0
    agent.use_env_config(getattr(env.unwrapped, "config", None))
    return agent, done, wall


def agent_extra(path: Path) -> dict[str, Any]:
    from agrl_ros.checkpoint import load_checkpoint

    return load_checkpoint(path).extra


def env_names(env: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Feature and action names of a scenario env (the env is their one source)."""
    return tuple(env.unwrapped.feature_names), tuple(env.unwrapped.action_names)
