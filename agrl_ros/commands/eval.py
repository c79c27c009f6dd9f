"""Greedy test episodes of a policy and the paper's test metrics (Tables 8-10).

The checkpoint defaults to the shipped lane-change policy; ``--policy keep|random|expert --scenario S`` runs a
reference policy (sim_bridge.reference) instead, with the same metrics. ``--supervisor monitor|enforce`` checks
every maneuver with the safety supervisor (docs/safety.md; enforce sends its replacement) and reports its vetoes.
``--json`` prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json

from agrl_ros.commands._args import add_env_argument, at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None, help="policy checkpoint (default: the shipped policy)")
    parser.add_argument(
        "--policy",
        choices=("keep", "random", "expert"),
        default=None,
        help="a reference policy instead of a checkpoint (needs --scenario)",
    )
    parser.add_argument(
        "--scenario",
        choices=("lane-change", "yielding", "merging"),
        default=None,
        help="scenario of a reference policy or of the shipped policy to run (default lane-change); "
        "a checkpoint knows its own",
    )
    parser.add_argument("--episodes", type=at_least(1), default=20, help="greedy test episodes")
    parser.add_argument("--seed", type=int, default=0, help="picks the test episodes (never the training ones)")
    parser.add_argument(
        "--supervisor",
        choices=("off", "monitor", "enforce"),
        default="off",
        help="check each maneuver against the safety rules: monitor counts vetoes, enforce also replaces the "
        "maneuver (docs/safety.md)",
    )
    add_env_argument(parser, ["road_engine=fast"])
    parser.add_argument("--out", default=None, help="also write the result (with per-episode rows) to this JSON file")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object (last line)")


def main(args: argparse.Namespace) -> int:
    import torch

    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.commands._args import UsageError, env_overrides
    from agrl_ros.evaluation import evaluate_checkpoint, evaluate_reference

    torch.set_num_threads(1)
    if args.policy and args.checkpoint:
        raise UsageError("give --checkpoint or --policy, not both")
    if args.policy:
        scenario = args.scenario or "lane-change"
        path = args.policy
        env = env_overrides(scenario, args.env)
        result = evaluate_reference(
            args.policy, scenario, args.episodes, args.seed, env, progress=True, supervisor=args.supervisor
        )
    else:
        path = args.checkpoint or shipped_policy_path(args.scenario or "lane-change")
        ckpt = load_checkpoint(path)  # a CheckpointError is one line at the CLI boundary
        if args.scenario and ckpt.scenario != args.scenario:
            raise UsageError(f"{path} is a {ckpt.scenario} policy, not a {args.scenario} one")
        env = env_overrides(ckpt.scenario, args.env)
        result = evaluate_checkpoint(path, args.episodes, args.seed, env, progress=True, supervisor=args.supervisor)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    print(f"{result['method']} on {result['scenario']}, {args.episodes} greedy episodes ({path})")
    print(format_metrics(result))
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "per_episode"}))
    return 0


def format_metrics(result: dict) -> str:
    """The test metrics as text: rates as a percentage with their count, the rest as mean ± std over episodes."""
    m, n = result["metrics"], result["episodes"]
    lines = []
    for key, name in (("success", "success rate"), ("collision", "collision rate")):
        count = round(m[key]["mean"] * n)
        lines.append(f"  {name:<15} {100 * m[key]['mean']:5.1f} %  ({count} of {n})")
    for key, name, digits, unit in (
        ("return", "return", 2, ""),
        ("avg_speed", "average speed", 1, " m/s"),
        ("safety_cost", "safety cost", 3, ""),
        ("comfort_cost", "comfort cost", 3, ""),
        ("merge_cost", "merge cost", 3, ""),
        ("steps", "decisions", 1, ""),
    ):
        lines.append(f"  {name:<15} {m[key]['mean']:.{digits}f} ± {m[key]['std']:.{digits}f}{unit}")
    if "supervisor" in result:
        sup = result["supervisor"]
        rules = ", ".join(f"{rule} {n}" for rule, n in sup["vetoes_by_rule"].items()) or "none"
        lines.append(
            f"  {'supervisor':<15} {sup['mode']}: {sup['vetoes']} vetoes in {sup['decisions']} decisions "
            f"({sup['vetoes_per_1000']:.1f} per 1,000; {rules}), {sup['collisions']} collisions, "
            f"{sup.get('no_lane', 0)} lane changes into no lane (kept lane, no veto)"
        )
    return "\n".join(lines)
