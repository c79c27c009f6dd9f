"""The supervisor's measurement (docs/safety.md): collisions, return and vetoes with it monitoring vs enforcing.

Runs the shipped policies and the expert on the same episodes of a split, once with the supervisor in
``monitor`` mode (it changes nothing, so these are the unsupervised episodes, with the vetoes it would have
made) and once in ``enforce`` mode. Resumable: each (scenario, policy, mode) keeps its rows in
``<out>/<split>-seed<seed>/<scenario>.<policy>.<mode>.json``, written after every chunk, and a rerun continues
where those end; chunks go round the combinations, so a stopped run leaves every one with about as many
episodes.
``--table`` prints the markdown table from what is there.

    python -m agrl_ros.commands.safety --episodes 1000 --seed 1 --out docs/results/safety
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

POLICIES = ("agrl", "expert")
MODES = ("monitor", "enforce")
SCENARIOS = ("lane-change", "yielding", "merging")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS), help="scenarios to run")
    parser.add_argument(
        "--policies", nargs="+", choices=POLICIES, default=list(POLICIES), help="agrl: the shipped policy"
    )
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES), help="supervisor modes to run")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes per scenario, policy and mode")
    parser.add_argument("--chunk", type=int, default=50, help="episodes run (and saved) at a time")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed: picks the split's episodes")
    parser.add_argument(
        "--split", choices=("test", "validation"), default="test", help="held-out test or validation episodes"
    )
    parser.add_argument("--engine", default="jit", help="road_engine of the env")
    parser.add_argument("--out", default="docs/results/safety", help="folder of the per-episode JSON")
    parser.add_argument("--table", action="store_true", help="only print the table of what has run")


def _path(args: argparse.Namespace, scenario: str, policy: str, mode: str) -> Path:
    return Path(args.out) / f"{args.split}-seed{args.seed}" / f"{scenario}.{policy}.{mode}.json"


def _load(path: Path) -> list[dict[str, Any]]:
    return json.loads(path.read_text())["rows"] if path.exists() else []


def _save(path: Path, header: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({**header, "rows": rows}, indent=0))
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> None:
    import torch

    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.evaluation import run_episodes

    torch.set_num_threads(1)
    env = {"road_engine": args.engine}
    models = {s: load_checkpoint(shipped_policy_path(s)).model for s in args.scenarios if "agrl" in args.policies}
    for start in range(0, args.episodes, args.chunk):
        for scenario in args.scenarios:
            for policy in args.policies:
                for mode in args.modes:
                    path = _path(args, scenario, policy, mode)
                    rows = _load(path)
                    end = min(start + args.chunk, args.episodes)
                    if len(rows) >= end:
                        continue
                    began = time.perf_counter()
                    actor = models[scenario] if policy == "agrl" else policy
                    new = run_episodes(
                        actor,
                        scenario,
                        end - len(rows),
                        args.seed,
                        env,
                        supervisor=mode,
                        split=args.split,
                        first_episode=len(rows),
                    )
                    header = {
                        "scenario": scenario,
                        "policy": str(shipped_policy_path(scenario)) if policy == "agrl" else policy,
                        "supervisor": mode,
                        "split": args.split,
                        "seed": args.seed,
                        "env_config": env,
                    }
                    _save(path, header, rows + new)
                    took = time.perf_counter() - began
                    print(f"{scenario} {policy} {mode}: {end} episodes ({took:.0f} s for {len(new)})", flush=True)


def table(args: argparse.Namespace) -> tuple[str, list[dict[str, Any]]]:
    """Markdown table: per scenario and policy, monitor (unsupervised) vs enforce on the episodes both ran.
    Vetoes and lane changes into no lane (no vetoes: the ego ignores them) are enforce's."""
    from agrl_ros.evaluation import summarise, supervisor_summary

    lines = [
        "| scenario | policy | episodes | collisions off → enforce | success off → enforce "
        "| return off → enforce (lost) | vetoes / 1,000 decisions | into no lane / 1,000 | vetoes by rule |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    out = []
    for scenario in args.scenarios:
        for policy in args.policies:
            runs = {mode: _load(_path(args, scenario, policy, mode)) for mode in MODES}
            n = min(len(rows) for rows in runs.values())
            if n == 0:
                continue
            off, on = runs["monitor"][:n], runs["enforce"][:n]
            m_off, m_on = summarise(off), summarise(on)
            r_off, r_on = m_off["return"]["mean"], m_on["return"]["mean"]
            s_off, s_on = supervisor_summary(off, "monitor"), supervisor_summary(on, "enforce")
            lost = 100.0 * (r_off - r_on) / abs(r_off)
            no_lane = 1000.0 * s_on["no_lane"] / s_on["decisions"]
            rules = ", ".join(f"{k} {v}" for k, v in s_on["vetoes_by_rule"].items()) or "none"
            lines.append(
                f"| {scenario} | {policy} | {n} | {s_off['collisions']} → {s_on['collisions']} "
                f"| {100 * m_off['success']['mean']:.1f} % → {100 * m_on['success']['mean']:.1f} % "
                f"| {r_off:.2f} → {r_on:.2f} ({lost:+.1f} %) | {s_on['vetoes_per_1000']:.2f} | {no_lane:.1f} "
                f"| {rules} |"
            )
            out.append(
                {
                    "scenario": scenario,
                    "policy": policy,
                    "episodes": n,
                    "return_off": r_off,
                    "return_enforce": r_on,
                    "return_lost_percent": lost,
                    "success_off": m_off["success"]["mean"],
                    "success_enforce": m_on["success"]["mean"],
                    "no_lane_per_1000": no_lane,
                    "off": s_off,
                    "enforce": s_on,
                    "collision_episodes_enforce": [r["episode"] for r in on if r["collision"]],
                    "collision_episodes_off": [r["episode"] for r in off if r["collision"]],
                }
            )
    return "\n".join(lines), out


def main(args: argparse.Namespace) -> int:
    if not args.table:
        run(args)
    text, summary = table(args)
    print(text)
    path = Path(args.out) / f"{args.split}-seed{args.seed}" / "summary.json"
    if summary:
        path.write_text(json.dumps({"engine": args.engine, "seed": args.seed, "rows": summary}, indent=1))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m agrl_ros.commands.safety", description=__doc__.split("\n")[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
