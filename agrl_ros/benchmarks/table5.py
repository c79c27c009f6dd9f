"""Table 5 of the paper: trainable parameters, learner update time and inference latency per method, in one run.

Per method (the agent ``agrl train`` builds, lane change): trainable parameters (the Q-network plus a trainable
intrinsic module: RND's predictor, ICM's encoder and models); the median learner update (``Agent.learn``: sample 256,
TD target, backward, Adam, soft update, the intrinsic module's own step) on a filled buffer; and the inference
latency of a deployment decision, ``Agent.act(obs, explore=False)`` (ε = 0: one forward pass of the Q-network,
as the paper deploys AGRL with exploration off), at batch 1. AGRL's exploratory training decision (forward at
s and s̃, LRP-KAN for every action, D_a) is timed beside it. One torch thread; the latencies are interleaved
over rounds so every method sees the same machine; ratios are against ``--baseline`` in the same run.

``--train-decisions N`` adds the training cost measured side by side: per method, the seed-batched learner on the
jit engine (as the study's grids train) runs ``--train-seeds`` fresh lane-change seeds for N decisions each, the
methods interleaved over ``--train-rounds`` rounds; the figure is seed-decisions per CPU-second (process plus env
children, so machine load that takes the CPU away does not count), median over rounds, and its ratio against
``--baseline``. It covers a run's first N decisions (ε near 1, so AGRL's exploratory path dominates), not a whole run.

``--runs DIR...`` adds the training time of finished runs: the training loop's own clock (episodes.csv ``wall_s``
at the last episode; runs that resumed are left out, their clock may miss a segment), grouped by method, road
engine and learner (one-seed loop or seed-batched), so that only runs of one engine and learner are compared.
The seed-batched learner trains all seeds of a batch in one process, so its wall time is the batch's.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

METHODS = ("dueling", "kan-idrl", "rnd", "simhash", "icm", "agrl")  # Table 5's rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--methods", nargs="*", default=list(METHODS), help="methods to time (hyperparams.METHODS)")
    parser.add_argument("--baseline", default="dueling", help="the method every ratio is against")
    parser.add_argument("--repeats", type=int, default=2000, help="timed decisions per method (after warm-up)")
    parser.add_argument("--updates", type=int, default=100, help="timed learner updates per method")
    parser.add_argument(
        "--train-decisions", type=int, default=0, help="decisions per seed of the side-by-side training rows (0: none)"
    )
    parser.add_argument("--train-seeds", type=int, default=4, help="seeds per batch of the training rows")
    parser.add_argument("--train-rounds", type=int, default=3, help="interleaved rounds of the training rows")
    parser.add_argument("--runs", nargs="*", default=[], help="folders of finished runs for the training-time rows")
    parser.add_argument("--json", action="store_true", help="end with one JSON line")


def trainable_parameters(agent) -> int:
    """Q-network parameters plus the intrinsic module's trainable ones (RND's frozen target does not count)."""
    from agrl_ros.models import count_parameters

    intrinsic = [p for p in agent.intrinsic.parameters() if p.requires_grad] if agent.intrinsic else []
    return count_parameters(agent.model) + sum(p.numel() for p in intrinsic)


def fill(agent, transitions: int = 2_000) -> None:
    """``transitions`` random transitions in the agent's buffer, so that ``Agent.learn`` samples full batches."""
    rng = np.random.default_rng(0)
    f = len(agent.feature_names)
    for _ in range(transitions):
        s, s2 = rng.uniform(-1, 1, f).astype(np.float32), rng.uniform(-1, 1, f).astype(np.float32)
        agent.observe(s, int(rng.integers(len(agent.action_names))), float(rng.normal()), s2, False, False)


def update_ms(agents: dict, updates: int, rounds: int = 5) -> dict[str, float]:
    """Median milliseconds per ``Agent.learn()`` of every agent, interleaved over ``rounds`` rounds (drift on a
    shared machine hits every method alike), after 5 warm-up updates each."""
    import time

    for agent in agents.values():
        fill(agent)
        for _ in range(5):
            agent.learn()
    samples: dict[str, list[float]] = {key: [] for key in agents}
    for _ in range(rounds):
        for key, agent in agents.items():
            for _ in range(max(1, updates // rounds)):
                start = time.perf_counter()
                agent.learn()
                samples[key].append(1e3 * (time.perf_counter() - start))
    return {key: float(np.median(v)) for key, v in samples.items()}


def training_rates(methods: list[str], decisions: int, seeds: int, rounds: int) -> dict[str, float]:
    """Median seed-decisions per CPU-second of each method's seed-batched training (lane change, jit engine, fresh
    seeds, ``decisions`` each), the methods interleaved over ``rounds`` rounds so that drift hits them alike."""
    from agrl_ros.benchmarks.train import run_batched

    for method in methods:  # compile (or load) the jit engine and each update path before any clock
        run_batched(method, "lane-change", 300, 2, "jit")
    samples: dict[str, list[float]] = {method: [] for method in methods}
    for _ in range(rounds):
        for method in methods:
            samples[method].append(run_batched(method, "lane-change", decisions, seeds, "jit")["per_cpu_s"])
    return {method: float(np.median(v)) for method, v in samples.items()}


def _training_clock(csv_path: Path) -> float | None:
    """The training loop's own clock at its last episode (episodes.csv ``wall_s``: evaluation not included)."""
    import csv

    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["wall_s"]) if rows and rows[-1].get("wall_s") else None


def training_times(dirs: list[str]) -> list[dict]:
    """Per (method, road engine, learner): finished runs, decisions and training wall time from done.json."""
    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    batch_sizes: dict[tuple[str, str, str], int] = {}
    for d in map(Path, dirs):
        for done in sorted(d.rglob("done.json")):
            meta = json.loads((done.parent / "run.json").read_text())
            result = json.loads(done.read_text())
            if result.get("resumed"):  # the clock of a resumed run may miss its first segment
                continue
            engine = (meta.get("env_config") or {}).get("road_engine", "fast")
            seeds = meta.get("batched_seeds")
            learner = f"seed-batched ({len(seeds)} seeds)" if seeds else "one-seed loop"
            batch_sizes[meta["method"], engine, learner] = len(seeds) if seeds else 1
            wall = _training_clock(done.parent / "episodes.csv")
            if wall:
                groups[meta["method"], engine, learner].append(
                    {"run": str(done.parent), "wall": wall, "decisions": result["steps"]}
                )
    rows = []
    for (method, engine, learner), members in sorted(groups.items()):
        wall = np.array([m["wall"] for m in members], dtype=np.float64)
        decisions = np.array([m["decisions"] for m in members], dtype=np.float64)
        rows.append(
            {
                "method": method,
                "engine": engine,
                "learner": learner,
                "runs": len(members),
                "wall_s_mean": float(wall.mean()),
                "wall_s_std": float(wall.std(ddof=1)) if len(wall) > 1 else 0.0,
                "decisions_mean": float(decisions.mean()),
                # a batch trains its seeds together: its decisions/s is every seed's decisions over the batch's
                # wall, so it needs the whole batch (None while some of its seeds have not finished)
                "decisions_per_s": (
                    float((decisions / wall).mean())
                    if not learner.startswith("seed-batched")
                    else float(decisions.sum() / wall.max())
                    if len(members) % batch_sizes[method, engine, learner] == 0
                    else None
                ),
                "folders": sorted({str(Path(m["run"]).parent) for m in members}),
            }
        )
    return rows


def main(args: argparse.Namespace) -> int:
    import torch

    from agrl_ros.agents import build_agent
    from agrl_ros.benchmarks.decision import time_rounds
    from agrl_ros.commands._args import UsageError
    from agrl_ros.hyperparams import METHODS as KNOWN
    from agrl_ros.training import make_env

    unknown = [m for m in [*args.methods, args.baseline] if m not in KNOWN]
    if unknown:
        raise UsageError(f"unknown methods {unknown}; known: {', '.join(KNOWN)}")
    methods = list(dict.fromkeys([args.baseline, *args.methods]))
    torch.set_num_threads(1)
    env = make_env("lane-change", {"road_engine": "fast"})
    features, actions = env.unwrapped.feature_names, env.unwrapped.action_names
    obs, _ = env.reset(seed=0)
    env.close()
    prior = torch.rand(len(features), generator=torch.Generator().manual_seed(0))  # any prior: timing only
    agents = {
        m: build_agent(
            m, features, actions, "lane-change", 0, prior=prior if KNOWN[m].prior else None, buffer_size=10_000
        )
        for m in methods
    }
    calls = {m: (lambda a=agents[m]: a.act(obs, explore=False)) for m in methods}
    if "agrl" in agents:  # the training-time exploratory decision: Alg. 1's attribution pass
        calls["agrl (exploratory step)"] = lambda a=agents["agrl"]: a.policy.decide(obs, 1.0)
    latency = {key: float(np.median(samples)) for key, samples in time_rounds(calls, args.repeats).items()}
    updates = update_ms(agents, args.updates)
    base_latency, base_update = latency[args.baseline], updates[args.baseline]
    rows = []
    print(f"lane change, batch 1, 1 torch thread; ratios against {args.baseline} in this run")
    print(f"{'method':<26} {'parameters':>10} {'update ms':>10} {'x':>6} {'decision us':>12} {'x':>6}")
    for key, us in latency.items():
        method = key.split(" ")[0]
        params = trainable_parameters(agents[method])
        update = updates[method] if key == method else None
        rows.append(
            {
                "method": key,
                "parameters": params,
                "update_ms": update,
                "update_ratio": None if update is None else update / base_update,
                "decision_us": us,
                "decision_ratio": us / base_latency,
            }
        )
        update_text = f"{update:10.2f} {update / base_update:6.2f}" if update is not None else f"{'':>10} {'':>6}"
        print(f"{key:<26} {params:>10,} {update_text} {us:12.1f} {us / base_latency:6.2f}")
    rates = (
        training_rates(methods, args.train_decisions, args.train_seeds, args.train_rounds)
        if args.train_decisions
        else {}
    )
    if rates:
        print(
            f"\ntraining, side by side: {args.train_seeds} fresh seeds x {args.train_decisions} decisions, "
            f"seed-batched, jit; median of {args.train_rounds} interleaved rounds"
        )
        for method, rate in rates.items():
            print(f"  {method:<16} {rate:8.1f} seed-decisions per CPU-second  {rates[args.baseline] / rate:6.2f}x time")
    training = training_times(args.runs) if args.runs else []
    if training:
        print("\ntraining time of finished runs (the training clock; resumed runs left out)")
        for r in training:
            print(
                f"  {r['method']:<16} {r['engine']:<5} {r['learner']:<26} {r['runs']:>3} runs  "
                f"{r['wall_s_mean']:8.1f} ± {r['wall_s_std']:6.1f} s  {r['decisions_mean']:9.0f} decisions  "
                + (f"{r['decisions_per_s']:7.0f} decisions/s" if r["decisions_per_s"] else "batch not finished")
            )
    if args.json:
        side_by_side = {
            "decisions_per_seed": args.train_decisions,
            "seeds": args.train_seeds,
            "rounds": args.train_rounds,
            "per_cpu_s": rates,
        }
        print(
            json.dumps(
                {
                    "baseline": args.baseline,
                    "methods": rows,
                    "training_side_by_side": side_by_side,
                    "training": training,
                }
            )
        )
    return 0
