"""Headroom table: keep, random and the rule-based expert on held-out seeds of every scenario, with the checks.

Example: ``agrl headroom --episodes 50 --out docs/results/reference`` (the docs/scenarios.md table). A scenario has
headroom when the expert's mean return reaches Table 3's R_th with at most 5 % collisions, lane keeping stays at
or below 0.85 R_th, and uniform random actions crash or fail in at least 80 % of episodes. Exit code 1 when a
check fails. ``--out DIR`` also writes one eval JSON per policy and scenario (the reference rows of
``agrl report --reference DIR``).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

SCENARIOS = ("lane-change", "yielding", "merging")
POLICIES = ("keep", "random", "expert")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agrl_ros.commands._args import at_least

    parser.add_argument("--scenario", nargs="*", choices=SCENARIOS, default=list(SCENARIOS), help="scenarios to check")
    parser.add_argument("--episodes", type=at_least(1), default=50, help="held-out episodes per policy and scenario")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed: picks the held-out episodes")
    parser.add_argument("--workers", type=at_least(1), default=2, help="processes (one scenario x policy each)")
    parser.add_argument("--out", default=None, help="write <policy>-<scenario>.json eval files here")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def evaluate(policy: str, scenario: str, episodes: int, seed: int) -> dict[str, Any]:
    """One reference policy on ``episodes`` held-out episodes, in the ``agrl eval --out`` format."""
    import torch

    from agrl_ros.evaluation import evaluate_reference

    torch.set_num_threads(1)
    return evaluate_reference(policy, scenario, episodes, seed)


def checks(scenario: str, results: dict[str, dict[str, Any]]) -> dict[str, bool]:
    """The three inequalities of the headroom issue for one scenario."""
    from agrl_ros.hyperparams import CONVERGENCE

    r_th = CONVERGENCE[scenario].threshold
    m = {name: result["metrics"] for name, result in results.items()}
    return {
        "expert_return_at_least_r_th": m["expert"]["return"]["mean"] >= r_th,
        "expert_collisions_at_most_5pct": m["expert"]["collision"]["mean"] <= 0.05,
        "keep_return_at_most_0.85_r_th": m["keep"]["return"]["mean"] <= 0.85 * r_th,
        "random_crash_or_fail_at_least_80pct": 1.0 - m["random"]["success"]["mean"] >= 0.80,
    }


def table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    from agrl_ros.hyperparams import CONVERGENCE

    lines = [
        "| scenario | R_th | policy | return (mean ± std) | success | collision | crash or fail | avg speed [m/s] "
        "| lane changes | steps |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scenario, by_policy in results.items():
        for policy, result in by_policy.items():
            m = result["metrics"]
            lane_changes = sum(r["lane_changes"] for r in result["per_episode"]) / max(len(result["per_episode"]), 1)
            lines.append(
                f"| {scenario} | {CONVERGENCE[scenario].threshold:g} | {policy} | {m['return']['mean']:.2f} ± "
                f"{m['return']['std']:.2f} | {100 * m['success']['mean']:.0f} % | {100 * m['collision']['mean']:.0f} % "
                f"| {100 * (1 - m['success']['mean']):.0f} % | {m['avg_speed']['mean']:.1f} | {lane_changes:.1f} | "
                f"{m['steps']['mean']:.1f} |"
            )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    jobs = [(policy, scenario) for scenario in args.scenario for policy in POLICIES]
    with ProcessPoolExecutor(max_workers=max(args.workers, 1)) as pool:
        futures = {job: pool.submit(evaluate, *job, args.episodes, args.seed) for job in jobs}
        results: dict[str, dict[str, dict[str, Any]]] = {}
        for (policy, scenario), future in futures.items():
            results.setdefault(scenario, {})[policy] = future.result()
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for scenario, by_policy in results.items():
            for policy, result in by_policy.items():
                (out / f"{policy}-{scenario}.json").write_text(json.dumps(result, indent=1) + "\n")
    verdict = {scenario: checks(scenario, by_policy) for scenario, by_policy in results.items()}
    print(table(results))
    print()
    for scenario, passed in verdict.items():
        failed = [name for name, ok in passed.items() if not ok]
        print(f"{scenario}: {'headroom ok' if not failed else 'FAILED ' + ', '.join(failed)}")
    if args.json:
        summary = {
            scenario: {
                policy: {k: v["mean"] for k, v in result["metrics"].items()} for policy, result in by_policy.items()
            }
            for scenario, by_policy in results.items()
        }
        print(json.dumps({"episodes": args.episodes, "results": summary, "checks": verdict}))
    return 0 if all(all(p.values()) for p in verdict.values()) else 1
