"""Simulation speed: decisions/s of each scenario, the fast road core against stock, and vectorised workers.

All with random actions, in one run, as medians over repeats (resets are not timed):

- each scenario (lane-change, yielding, merging) with its default config, and stock ``highway-v0`` (4 lanes,
  50 vehicles, 15 Hz) as the baseline;
- lane change with ``road_engine`` "fast" (FastRoad + sim_bridge.fast_vehicles) and "stock" at 20, 50 and 100
  vehicles (the traffic window is stretched so that that many vehicles fit at the paper's ~30 m spacing), with the
  ratio; fast and stock alternate within each repeat so that they see the same machine load;
- lane change with ``road_engine`` "jit" (sim_bridge.jit_env: numba-compiled traffic on arrays), alone at the
  default config (``jit_vs_fast``, against the lane-change figure above) and at the traffic sizes above
  (``jit_vs_stock_50``), and ``--batch`` envs stepped per call in ``JitVectorEnv`` (``jit_batch16_vs_fast``, per
  env step; its autoresets, which build the scene in Python, are left out as the other figures leave resets out,
  and given separately as ``..._with_resets``);
- lane change (fast) in ``sim_bridge.vector.make_vector_env`` with 1 and 2 workers on the same envs (seeds):
  total decisions/s, and
  beside it the machine's own ceiling: the same number of plain processes, each stepping its own env with no
  vector env, pipes or shared memory (``parallel``). ``vector_2_vs_1`` can only be as good as
  ``parallel_2_vs_1``: where both are ~1, the cores were not free (other work on them), not the workers slow.

The JSON line has one key per scenario, ``stock_highway_v0``, ``fast_vs_stock_50`` (lane change, 50 vehicles),
``jit_vs_fast``, ``jit_batch16_vs_fast``, ``jit_vs_stock_50``, ``vector_2_vs_1``, ``parallel_2_vs_1`` and the
details under ``engines``, ``vector`` and ``parallel``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import statistics
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from agrl_ros.commands._args import at_least
from msg_spec.topics import SCENARIOS

STOCK_HIGHWAY = {"lanes_count": 4, "vehicles_count": 50, "simulation_frequency": 15, "policy_frequency": 1}
SPACING = 30.0  # [m] the paper's initial spacing; lane change has 4 lanes
LANE_CHANGE_LANES = 4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--decisions", type=int, default=20, help="timed decisions per repeat and figure")
    parser.add_argument("--repeats", type=int, default=3, help="repeats per figure (the median is reported)")
    parser.add_argument("--vehicles", type=int, nargs="+", default=[20, 50, 100], help="traffic sizes for fast/stock")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="vector env sizes")
    parser.add_argument(
        "--vector-decisions",
        type=at_least(1),
        default=300,
        help="timed decisions per env and repeat for the vector and plain-process figures",
    )
    parser.add_argument(
        "--jit-decisions", type=at_least(1), default=200, help="timed decisions per repeat of the jit figures"
    )
    parser.add_argument("--batch", type=at_least(1), default=16, help="envs per call of the batched jit figure")
    parser.add_argument("--json", action="store_true", help="end with one JSON line")


def lane_change_traffic(vehicles: int) -> dict[str, Any]:
    """Lane-change config with about ``vehicles`` vehicles alive: the window holds them at SPACING."""
    length = vehicles * SPACING / LANE_CHANGE_LANES
    behind = length * 110.0 / 270.0  # keep the scenario's default 110:160 split around the ego
    # the paper's dense 30 m spacing (the calibrated scenario uses 60 m), so that many vehicles fit a short window
    return {
        "vehicles_count": vehicles,
        "traffic_window": [behind, length - behind],
        "spacing_mean": SPACING,
        "spacing_min": 25.0,
    }


def _vehicles(env: Any) -> int:
    """Vehicles on the road now (the jit engine keeps them in its arrays, not in ``road.vehicles``)."""
    binding = getattr(env, "jit_binding", None)
    return binding[0].vehicles(binding[1]) if binding else len(env.road.vehicles)


def run_env(env: gym.Env, decisions: int, seed: int) -> tuple[float, float]:
    """(decisions/s, mean number of vehicles) over ``decisions`` random-action steps; resets are not timed."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    env.step(env.action_space.sample())  # warm-up: first-step allocations
    elapsed, counts, episode = 0.0, [], 0
    for _ in range(decisions):
        action = env.action_space.sample()
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - start
        counts.append(_vehicles(env.unwrapped))
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + 1000 * episode)
    env.close()
    return decisions / elapsed, float(np.mean(counts))


def run_vector(workers: int, decisions: int, seed: int, envs: int) -> float:
    """Total decisions/s of ``envs`` lane-change envs (seeds ``seed`` …), ``workers`` at a time in
    ``make_vector_env`` (process start-up not timed): every worker count steps the same envs, so that the
    2-vs-1 ratio compares the same work (traffic differs by seed, and a step's cost with it)."""
    from sim_bridge.vector import make_vector_env

    elapsed = 0.0
    for group in range(envs // workers):
        first = seed + group * workers
        vector = make_vector_env("lane-change", workers, seed=first, road_engine="fast")
        try:
            # env i takes actions from its own RNG (seed + i), as in run_parallel: the same actions whatever
            # the worker count
            rngs = [np.random.default_rng(first + i) for i in range(workers)]
            n_actions = int(vector.single_action_space.n)
            vector.reset()
            vector.step(np.array([rng.integers(n_actions) for rng in rngs]))
            start = time.perf_counter()
            for _ in range(decisions):  # per env: every worker makes as many decisions as a single env does
                vector.step(np.array([rng.integers(n_actions) for rng in rngs]))
            elapsed += time.perf_counter() - start
        finally:
            vector.close()
    return decisions * envs / elapsed


def run_jit_batch(envs: int, decisions: int, seed: int) -> tuple[float, float]:
    """(env-steps/s without and with the autoresets) of ``JitVectorEnv("lane-change", envs)`` with random
    actions: ``decisions`` calls of one step for every env; the first call (compilation cache load) not timed."""
    from sim_bridge.jit_env import JitVectorEnv

    vector = JitVectorEnv("lane-change", envs, seed=seed)
    vector.reset()
    rng = np.random.default_rng(seed)
    n_actions = int(vector.single_action_space.n)
    vector.step(rng.integers(n_actions, size=envs))
    vector.autoreset_seconds = 0.0
    start = time.perf_counter()
    for _ in range(decisions):
        vector.step(rng.integers(n_actions, size=envs))
    elapsed = time.perf_counter() - start
    vector.close()
    steps = decisions * envs
    return steps / (elapsed - vector.autoreset_seconds), steps / elapsed


def _plain_worker(decisions: int, seed: int, ready, results) -> None:
    """One process stepping one lane-change env: the work of a vector-env worker without the vector env."""
    import sim_bridge

    env = sim_bridge.make("lane-change", road_engine="fast")
    env.reset(seed=seed)
    rng, n_actions = np.random.default_rng(seed), int(env.action_space.n)  # run_vector's actions for this env
    env.step(int(rng.integers(n_actions)))
    ready.wait()  # all processes start timing together
    start = time.perf_counter()
    for _ in range(decisions):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(n_actions)))
        if terminated or truncated:
            env.reset()
    results.put(time.perf_counter() - start)
    env.close()


def run_parallel(processes: int, decisions: int, seed: int, envs: int) -> float:
    """Total decisions/s of ``envs`` envs in independent plain processes, ``processes`` at a time (the
    machine's parallel ceiling for the same envs as ``run_vector``)."""
    ctx = mp.get_context("fork")  # as the vector env's workers
    elapsed = 0.0
    for group in range(envs // processes):
        ready, results = ctx.Barrier(processes + 1), ctx.Queue()
        workers = [
            ctx.Process(
                target=_plain_worker, args=(decisions, seed + group * processes + i, ready, results), daemon=True
            )
            for i in range(processes)
        ]
        for w in workers:
            w.start()
        ready.wait()
        elapsed += max(results.get(timeout=600) for _ in workers)  # until the slowest is done, like a vector step
        for w in workers:
            w.join()
    return decisions * envs / elapsed


def main(args: argparse.Namespace) -> int:
    import highway_env  # noqa: F401  (registers highway-v0)

    import sim_bridge

    jobs: list[tuple[str, Callable[[int], tuple[float, float]]]] = []
    for name in SCENARIOS:
        jobs.append((name, lambda seed, name=name: run_env(sim_bridge.make(name), args.decisions, seed)))
    jobs.append(
        ("stock_highway_v0", lambda seed: run_env(gym.make("highway-v0", config=STOCK_HIGHWAY), args.decisions, seed))
    )
    jobs.append(
        ("jit", lambda seed: run_env(sim_bridge.make("lane-change", road_engine="jit"), args.jit_decisions, seed))
    )
    # (env-steps/s, the same with autoresets) in the (rate, count) slots of a sample
    jobs.append(("jit_batch", lambda seed: run_jit_batch(args.batch, args.jit_decisions, seed)))
    for n in args.vehicles:
        for engine in ("fast", "stock", "jit"):
            config = {**lane_change_traffic(n), "road_engine": engine}
            decisions = args.jit_decisions if engine == "jit" else args.decisions
            jobs.append(
                (
                    f"{engine}@{n}",
                    lambda seed, config=config, d=decisions: run_env(sim_bridge.make("lane-change", **config), d, seed),
                )
            )
    envs, steps = math.lcm(*args.workers), args.vector_decisions
    for k in args.workers:
        jobs.append((f"vector@{k}", lambda seed, k=k: (run_vector(k, steps, 100 * seed, envs), float("nan"))))
        jobs.append((f"parallel@{k}", lambda seed, k=k: (run_parallel(k, steps, 100 * seed, envs), float("nan"))))

    samples: dict[str, list[tuple[float, float]]] = {key: [] for key, _ in jobs}
    with tqdm(total=len(jobs) * args.repeats, desc="bench sim", unit="figure") as bar:
        for repeat in range(args.repeats):  # interleaved, so every figure sees the same mix of load
            for key, job in jobs:
                bar.set_postfix_str(key)
                samples[key].append(job(repeat))
                bar.update()
    rate = {key: statistics.median(r for r, _ in values) for key, values in samples.items()}
    count = {key: statistics.median(c for _, c in values) for key, values in samples.items()}

    engines = {
        str(n): {
            "fast": rate[f"fast@{n}"],
            "stock": rate[f"stock@{n}"],
            "jit": rate[f"jit@{n}"],
            "ratio": rate[f"fast@{n}"] / rate[f"stock@{n}"],
            "jit_vs_stock": rate[f"jit@{n}"] / rate[f"stock@{n}"],
            "vehicles": count[f"fast@{n}"],
        }
        for n in args.vehicles
    }
    jit = {
        "jit": rate["jit"],
        "jit_batch": rate["jit_batch"],
        "jit_batch_with_resets": count["jit_batch"],
        "batch": args.batch,
        "jit_vs_fast": rate["jit"] / rate["lane-change"],
        f"jit_batch{args.batch}_vs_fast": rate["jit_batch"] / rate["lane-change"],
        f"jit_batch{args.batch}_with_resets_vs_fast": count["jit_batch"] / rate["lane-change"],
    }
    vector = {str(k): rate[f"vector@{k}"] for k in args.workers}
    parallel = {str(k): rate[f"parallel@{k}"] for k in args.workers}
    print(f"decisions/s, random actions, median of {args.repeats} x {args.decisions} decisions")
    for key in (*SCENARIOS, "stock_highway_v0"):
        print(f"  {key:<18} {rate[key]:8.1f}   ({count[key]:.0f} vehicles)")
    print("lane change, fast and jit vs stock engine (road and vehicles):")
    for n, row in engines.items():
        print(
            f"  {n:>4} vehicles (~{row['vehicles']:.0f} alive)  fast {row['fast']:7.1f}  stock {row['stock']:7.1f}"
            f"  ratio {row['ratio']:5.2f}   jit {row['jit']:8.1f}  jit/stock {row['jit_vs_stock']:6.1f}"
        )
    print(
        f"lane change (default), jit engine: {jit['jit']:.1f} decisions/s ({jit['jit_vs_fast']:.1f}x fast); "
        f"{args.batch} envs per call: {jit['jit_batch']:.1f} env-steps/s "
        f"({jit[f'jit_batch{args.batch}_vs_fast']:.1f}x fast; with the autoresets "
        f"{jit['jit_batch_with_resets']:.1f}, {jit[f'jit_batch{args.batch}_with_resets_vs_fast']:.1f}x)"
    )
    print(
        f"lane change (fast) vectorised, the same {envs} envs x {steps} decisions each, total decisions/s "
        "(plain processes: the machine's ceiling):"
    )
    for k, value in vector.items():
        print(f"  {k} worker(s)  {value:7.1f}   {k} plain process(es) {parallel[k]:7.1f}")
    scaling = {}
    if "1" in vector and "2" in vector:
        scaling = {"vector_2_vs_1": vector["2"] / vector["1"], "parallel_2_vs_1": parallel["2"] / parallel["1"]}
        print(
            f"  2 vs 1: vector env {scaling['vector_2_vs_1']:.2f}x, plain processes {scaling['parallel_2_vs_1']:.2f}x"
        )
    if args.json:
        result: dict[str, Any] = {key: rate[key] for key in (*SCENARIOS, "stock_highway_v0")}
        if "50" in engines:
            result["fast_vs_stock_50"] = engines["50"]["ratio"]
            result["jit_vs_stock_50"] = engines["50"]["jit_vs_stock"]
        result.update(jit)
        result.update(
            scaling,
            engines=engines,
            vector=vector,
            parallel=parallel,
            decisions=args.decisions,
            vector_decisions=steps,
            jit_decisions=args.jit_decisions,
            repeats=args.repeats,
        )
        print(json.dumps(result))
    return 0
