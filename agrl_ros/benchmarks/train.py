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

``--seeds S`` measures the seed-batched learner instead (``agrl train --seeds``): S seeds of AGRL and of Dueling
DQN in one process on ``--batch-engine`` (default jit) against one-seed ``agrl train`` of the same method and SB3
DQN on today's default engine (fast), in the same run, each for ``--decisions`` decisions per seed. The figure
is seed-decisions per CPU-second (user + system time of the process and its env children): "per core",
whatever number of cores a loop keeps busy. It prints the batch's per-decision split (act, env, update) and
each update's arithmetic limit: its flop count at the rate this machine multiplies 256×256 float32 matrices on
one thread.
"""

from __future__ import annotations

import argparse
import json
import os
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
    parser.add_argument(
        "--seeds", type=int, default=0, help="measure the seed-batched learner with this many seeds (0: the loops)"
    )
    parser.add_argument(
        "--batch-engine", choices=("fast", "jit"), default="jit", help="the batched runs' road_engine (default jit)"
    )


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


# ---- --seeds: the seed-batched learner ------------------------------------------------------------------------
BATCHED_METHODS = ("agrl", "dueling")
UPDATE_FLOPS = {"agrl": 10e6, "dueling": 150e6}  # one batch-256 update, forward + backward (issue 19's estimates)


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its waited-for children (the env processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _timed(fn) -> tuple[Any, float, float]:
    wall, cpu = time.perf_counter(), _cpu_seconds()
    out = fn()
    return out, time.perf_counter() - wall, _cpu_seconds() - cpu


def _prior(method: str, scenario: str) -> str | None:
    from agrl_ros.checkpoint import shipped_prior_path
    from agrl_ros.hyperparams import method_spec

    return str(shipped_prior_path(scenario)) if method_spec(method).prior else None


def run_single(method: str, scenario: str, decisions: int, seed: int) -> dict[str, float]:
    from agrl_ros.training import train

    with tempfile.TemporaryDirectory(prefix="agrl-bench-seeds-") as out:
        summary, wall, cpu = _timed(
            lambda: train(
                scenario,
                method,
                seed,
                out,
                episodes=10**6,
                prior=_prior(method, scenario),
                env_config=_env_config(),
                checkpoint_every=10**6,
                max_steps=decisions,
                progress=False,
                tensorboard=False,
            )
        )
    return {"per_cpu_s": summary["steps"] / cpu, "per_s": summary["steps"] / wall, "updates": summary["updates"]}


def run_batched(method: str, scenario: str, decisions: int, seeds: int, engine: str) -> dict[str, Any]:
    from agrl_ros.batched import resolve_update, train_seeds

    profile: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="agrl-bench-seeds-") as out:
        outs = [f"{out}/s{s}" for s in range(seeds)]
        summaries, wall, cpu = _timed(
            lambda: train_seeds(
                scenario,
                method,
                list(range(seeds)),
                outs,
                episodes=10**6,
                prior=_prior(method, scenario),
                env_config={"road_engine": engine},
                checkpoint_every=10**6,
                max_steps=decisions,
                progress=False,
                tensorboard=False,
                profile=profile,
            )
        )
    n = sum(s["steps"] for s in summaries)
    split = {f"{k}_ms": 1e3 * v / n for k, v in profile.items()}  # per seed-decision, wall
    return {"per_cpu_s": n / cpu, "per_s": n / wall, "update_path": resolve_update("auto", method), **split}


def matmul_flops_per_s() -> float:
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    ms = _median_ms(lambda: a @ b, 200)
    return 2 * 256**3 / (ms / 1e3)


def main_seeds(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    with_sb3 = sb3_available()
    _warm(with_sb3)
    result: dict[str, Any] = {
        "scenario": args.scenario,
        "decisions_per_seed": args.decisions,
        "seeds": args.seeds,
        "batch_engine": args.batch_engine,
        "single_engine": _env_config()["road_engine"],
    }
    rate = matmul_flops_per_s()
    result["matmul_gflops"] = round(rate / 1e9, 2)
    for method in BATCHED_METHODS:  # compile (or load) the jit engine and the fused step before any clock
        run_batched(method, args.scenario, 300, 2, args.batch_engine)
    for method in BATCHED_METHODS:
        single = run_single(method, args.scenario, args.decisions, args.seed)
        batched = run_batched(method, args.scenario, args.decisions, args.seeds, args.batch_engine)
        ratio = batched["per_cpu_s"] / single["per_cpu_s"]
        result[method] = {
            "single": single,
            "batched": batched,
            "update_flop_limit_ms": 1e3 * UPDATE_FLOPS[method] / rate,
        }
        result[f"batched_vs_single_{method}"] = round(ratio, 2)
        print(
            f"{method}: one seed {single['per_cpu_s']:7.1f}, {args.seeds} seeds batched {batched['per_cpu_s']:7.1f} "
            f"seed-decisions per CPU-second: {ratio:.2f}x (update path {batched['update_path']})"
        )
        print(
            f"  batch per seed-decision (wall ms): act {batched['act_ms']:.3f}, env {batched['env_ms']:.3f}, "
            f"update {batched['update_ms']:.3f}; its flop limit {result[method]['update_flop_limit_ms']:.3f} ms"
        )
    if with_sb3:
        sb3, wall, cpu = _timed(lambda: run_sb3(args.scenario, args.decisions, args.seed))
        result["sb3_per_cpu_s"] = sb3["steps"] / cpu
        result["batched_vs_sb3"] = round(result["dueling"]["batched"]["per_cpu_s"] / result["sb3_per_cpu_s"], 2)
        result["batched_agrl_vs_sb3"] = round(result["agrl"]["batched"]["per_cpu_s"] / result["sb3_per_cpu_s"], 2)
        print(
            f"SB3 DQN {HIDDEN}: {result['sb3_per_cpu_s']:7.1f} decisions per CPU-second; batched Dueling / SB3 "
            f"{result['batched_vs_sb3']:.2f}x, batched AGRL / SB3 {result['batched_agrl_vs_sb3']:.2f}x"
        )
    if args.json:
        print(json.dumps(result))
    return 0


def main(args: argparse.Namespace) -> int:
    if args.seeds:
        return main_seeds(args)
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
