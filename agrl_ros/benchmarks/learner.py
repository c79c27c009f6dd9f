"""Learner update time per batch for each backbone, and training decisions/s with and without learning.

Update time: one ``Agent.learn()`` (sample 256, TD target, backward, Adam, soft update) on a filled buffer.
Decisions/s: the real scenario env in the loop (act → step → observe [→ learn]), with and without the
simulator's share (the agent-only rate counts just act + observe [+ learn]). ε is held at 0.3 so AGRL's
exploratory attribution pass runs on about a third of the decisions.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

BACKBONES = {
    "dqn": "MLP [256, 256]",
    "ddqn": "MLP [256, 256], double",
    "dueling": "MLP [256, 256], dueling",
    "kan-idrl": "KAN [36-6-(1+A)]",
    "agrl-uniform-pa": "PAE-KAN (gate)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--steps", type=int, default=150, help="env decisions per decisions/s measurement")
    parser.add_argument("--methods", nargs="*", default=["dueling", "kan-idrl", "agrl"])
    parser.add_argument("--scenario", default="lane-change")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")


def _fill(agent, n: int, rng: np.random.Generator) -> None:
    f = len(agent.feature_names)
    for _ in range(n):
        s, s2 = rng.uniform(-1, 1, f).astype(np.float32), rng.uniform(-1, 1, f).astype(np.float32)
        agent.observe(s, int(rng.integers(len(agent.action_names))), float(rng.normal()), s2, False, False)


def update_time(method: str, feature_names, action_names, scenario: str, updates: int) -> float:
    from agrl_ros.agents import build_agent

    agent = build_agent(method, feature_names, action_names, scenario, 0, buffer_size=10_000)
    _fill(agent, 2_000, np.random.default_rng(0))
    for _ in range(5):
        agent.learn()
    start = time.perf_counter()
    for _ in range(updates):
        agent.learn()
    return (time.perf_counter() - start) / updates


def decisions_per_second(method: str, scenario: str, steps: int, learn: bool, prior) -> tuple[float, float]:
    """(loop decisions/s including the simulator, agent-only decisions/s: act + observe [+ learn])."""
    from agrl_ros.agents import build_agent
    from agrl_ros.training import make_env

    env = make_env(scenario, {"road_engine": "fast"})
    names = env.unwrapped.feature_names, env.unwrapped.action_names
    agent = build_agent(
        method,
        *names,
        scenario,
        0,
        prior=prior if method.startswith("agrl") else None,
        buffer_size=10_000,
        eps_decay=0.0,
        eps_start=0.3,
        eps_end=0.3,
    )
    _fill(agent, 300, np.random.default_rng(0))
    obs, _ = env.reset(seed=0)
    agent_s, start = 0.0, time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        d = agent.act(obs)
        agent_s += time.perf_counter() - t0
        next_obs, r, term, trunc, _ = env.step(d.action)
        t0 = time.perf_counter()
        agent.observe(obs, d.action, r, next_obs, term, trunc)
        if learn:
            agent.learn()
        agent_s += time.perf_counter() - t0
        obs = env.reset()[0] if term or trunc else next_obs
    env.close()
    return steps / (time.perf_counter() - start), steps / agent_s


def main(args: argparse.Namespace) -> int:
    from agrl_ros.checkpoint import load_prior, shipped_prior_path
    from agrl_ros.training import env_names, make_env

    torch.set_num_threads(args.threads)
    env = make_env(args.scenario, {"road_engine": "fast"})
    features, actions = env_names(env)
    env.close()
    result: dict = {"threads": args.threads, "batch": 256, "update_ms": {}, "decisions_per_s": {}}
    for method, label in BACKBONES.items():
        ms = 1e3 * update_time(method, features, actions, args.scenario, args.updates)
        result["update_ms"][method] = round(ms, 3)
        print(f"update  {method:<16} {label:<26} {ms:8.2f} ms/batch")
    prior = load_prior(shipped_prior_path())
    for method in args.methods:
        for learn in (False, True):
            loop, agent_only = decisions_per_second(method, args.scenario, args.steps, learn, prior)
            key = f"{method}{'+learn' if learn else ''}"
            result["decisions_per_s"][key] = {"loop": round(loop, 2), "agent_only": round(agent_only, 1)}
            print(
                f"decide  {key:<22} ε=0.3 {loop:8.1f} decisions/s with the {args.scenario} simulator, "
                f"{agent_only:8.1f}/s agent alone"
            )
    if args.json:
        print(json.dumps(result))
    return 0
