"""Training loop speed: `agrl train --method dueling` against Stable-Baselines3 DQN, same env, same settings.

Both train on the same scenario env (default lane change, fast engine) for the same number of decisions with
the paper's DQN settings: a [256, 256] ReLU MLP, batch 256, γ from Table 2 (0.8 for lane change), one gradient
step per decision, soft target update τ = 0.005 after every step, Adam at the same learning rate, gradient norm
clipped at the same value, updates from the same buffer fill on, one torch thread each. The two alternate
(agrl, SB3, agrl, ...) so that each repeat sees the same machine load; the figures are medians.

Besides the loops' decisions/s the benchmark times, in the same run, what each loop is made of: one
``env.step`` (random actions), one agrl update (``Agent.learn``) and one SB3 update (``DQN.train`` with one
gradient step). Stable-Baselines3 is an optional benchmark dependency (``requirements-bench.txt``); without it
the SB3 rows are skipped with a line that says so.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from typing import Any

import numpy as np
import torch

METHOD = "dueling"
HIDDEN = [256, 256]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--decisions", type=int, default=3000, help="decisions per training run")
    parser.add_argument("--repeats", type=int, default=1, help="alternating agrl/SB3 pairs (medians reported)")
    parser.add_argument("--scenario", default="lane-change")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parts", type=int, default=200, help="timed env steps and updates for the breakdown")
    parser.add_argument("--json", action="store_true", help="end with one JSON line")


def _env_config() -> dict[str, Any]:
    return {"road_engine": "fast"}


def run_agrl(scenario: str, decisions: int, seed: int) -> dict[str, float]:
    """`agrl train --method dueling` (``training.train``) for ``decisions`` decisions: decisions/s of the call."""
    from agrl_ros.training import train

    with tempfile.TemporaryDirectory(prefix="agrl-bench-train-") as out:
        start = time.perf_counter()
        summary = train(
            scenario,
            METHOD,
            seed,
            out,
            episodes=10**6,
            env_config=_env_config(),
            checkpoint_every=10**6,
            max_steps=decisions,
            progress=False,
            tensorboard=False,
        )
        elapsed = time.perf_counter() - start
    return {"decisions_per_s": summary["steps"] / elapsed, "steps": summary["steps"], "updates": summary["updates"]}


def sb3_available() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def _sb3_model(scenario: str, seed: int):
    from stable_baselines3 import DQN

    from agrl_ros.hyperparams import scenario_config
    from agrl_ros.training import make_env

    cfg = scenario_config(scenario)
    return DQN(
        "MlpPolicy",
        make_env(scenario, _env_config()),
        learning_rate=cfg.lr,
        buffer_size=cfg.buffer_size,
        learning_starts=max(cfg.batch_size, cfg.learning_starts),
        batch_size=cfg.batch_size,
        tau=cfg.tau,
        gamma=cfg.gamma,
        train_freq=cfg.train_every,
        gradient_steps=1,
        target_update_interval=1,
        exploration_initial_eps=cfg.eps_start,
        exploration_final_eps=cfg.eps_end,
        max_grad_norm=cfg.grad_clip,
        policy_kwargs={"net_arch": HIDDEN},
        seed=seed,
        device="cpu",
        verbose=0,
    )


def run_sb3(scenario: str, decisions: int, seed: int) -> dict[str, float]:
    """SB3 DQN with the same settings for ``decisions`` decisions: decisions/s of ``learn`` plus construction."""
    start = time.perf_counter()
    model = _sb3_model(scenario, seed)
    model.learn(total_timesteps=decisions)
    elapsed = time.perf_counter() - start
    model.get_env().close()
    return {"decisions_per_s": model.num_timesteps / elapsed, "steps": model.num_timesteps}


def _median_ms(fn, n: int) -> float:
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def parts(scenario: str, n: int, seed: int, with_sb3: bool) -> dict[str, float]:
    """Median ms of one env.step, one agrl update and (if installed) one SB3 update, on filled buffers."""
    from agrl_ros.agents import build_agent
    from agrl_ros.training import env_names, make_env

    env = make_env(scenario, _env_config())
    env.reset(seed=seed)
    env.action_space.seed(seed)

    def step() -> None:
        if any(env.step(env.action_space.sample())[2:4]):
            env.reset()

    out = {"env_step_ms": _median_ms(step, n)}
    agent = build_agent(METHOD, *env_names(env), scenario, seed, buffer_size=10_000)
    rng = np.random.default_rng(seed)
    features = len(agent.feature_names)
    for _ in range(2_000):
        s, s2 = rng.uniform(-1, 1, features).astype(np.float32), rng.uniform(-1, 1, features).astype(np.float32)
        agent.observe(s, int(rng.integers(len(agent.action_names))), float(rng.normal()), s2, False, False)
    out["agrl_update_ms"] = _median_ms(agent.learn, n)
    env.close()
    if with_sb3:
        model = _sb3_model(scenario, seed)
        model.learn(total_timesteps=model.learning_starts + 300)  # a filled buffer, its logger set up
        out["sb3_update_ms"] = _median_ms(lambda: model.train(gradient_steps=1, batch_size=model.batch_size), n)
        model.get_env().close()
    return out


def _warm(with_sb3: bool) -> None:
    """Pay the one-off imports (highway-env ~2 s, torch's optimiser machinery ~2.5 s at the first Adam, SB3)
    before any clock starts: otherwise the first loop timed carries them."""
    import sim_bridge  # noqa: F401

    torch.optim.Adam([torch.zeros(1, requires_grad=True)], foreach=True)
    if with_sb3:
        import stable_baselines3  # noqa: F401


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)  # both loops: one torch thread (agrl train sets it too)
    with_sb3 = sb3_available()
    _warm(with_sb3)
    if not with_sb3:
        print("stable-baselines3 is not installed: SB3 rows skipped (.venv/bin/pip install -r requirements-bench.txt)")
    runs: dict[str, list[dict[str, float]]] = {"agrl": [], "sb3": []}
    for repeat in range(args.repeats):
        runs["agrl"].append(run_agrl(args.scenario, args.decisions, args.seed + repeat))
        if with_sb3:
            runs["sb3"].append(run_sb3(args.scenario, args.decisions, args.seed + repeat))
    result: dict[str, Any] = {
        "scenario": args.scenario,
        "decisions": args.decisions,
        "repeats": args.repeats,
        "method": METHOD,
        "threads": torch.get_num_threads(),
        "sb3": with_sb3,
    }
    result["agrl_decisions_per_s"] = statistics.median(r["decisions_per_s"] for r in runs["agrl"])
    result["agrl_updates"] = runs["agrl"][-1]["updates"]
    print(
        f"agrl train --method {METHOD}: {result['agrl_decisions_per_s']:7.1f} decisions/s "
        f"({args.decisions} decisions, {result['agrl_updates']} updates, median of {args.repeats})"
    )
    if with_sb3:
        result["sb3_decisions_per_s"] = statistics.median(r["decisions_per_s"] for r in runs["sb3"])
        result["agrl_vs_sb3"] = result["agrl_decisions_per_s"] / result["sb3_decisions_per_s"]
        result["agrl_vs_sb3_pairs"] = [
            a["decisions_per_s"] / b["decisions_per_s"] for a, b in zip(runs["agrl"], runs["sb3"], strict=True)
        ]
        print(f"SB3 DQN {HIDDEN}:              {result['sb3_decisions_per_s']:7.1f} decisions/s")
        print(
            f"agrl / SB3: {result['agrl_vs_sb3']:.2f}x (pairs: "
            + ", ".join(f"{r:.2f}" for r in result["agrl_vs_sb3_pairs"])
            + ")"
        )
    breakdown = parts(args.scenario, args.parts, args.seed, with_sb3)
    result.update({key: round(value, 3) for key, value in breakdown.items()})
    print("parts (median ms): " + ", ".join(f"{key} {value:.2f}" for key, value in breakdown.items()))
    if args.json:
        print(json.dumps(result))
    return 0
