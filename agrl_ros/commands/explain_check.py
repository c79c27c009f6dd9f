"""How faithful the attributions are: deletion / insertion AOPC, infidelity, sensitivity, zero inputs, randomisation.

``agrl explain-check --scenario lane-change --states 400 --out docs/results/faithfulness_lane-change`` drives
the scenario env with the policy (greedy; default: the shipped one) for N real states, scores every
attribution method of ``agrl_ros.faithfulness`` on them (the project's ``lrp`` and ``lrp-ref``, captum's
InputXGradient, IntegratedGradients and Occlusion, a random order) and writes ``OUT.json`` (every figure and
the mean curves), ``OUT.md`` (the table and issue 25's targets) and ``OUT.png`` (deletion and insertion
curves). Prints the table; ``--json`` ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from agrl_ros.commands._args import add_env_argument, at_least

TARGET_SHARE_OF_IG = 0.9  # issue 25: lrp-ref's deletion AOPC ≥ 90 % of IntegratedGradients'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None, help="PAE-KAN policy (default: the shipped one of --scenario)")
    parser.add_argument(
        "--scenario",
        choices=("lane-change", "yielding", "merging"),
        default=None,
        help="scenario of the shipped policy (default lane-change); a checkpoint knows its own",
    )
    parser.add_argument("--states", type=at_least(1), default=400, help="N, real states visited by the policy")
    parser.add_argument("--seed", type=int, default=12345, help="episode seeds of the states (seed, seed + 1, ...)")
    parser.add_argument("--out", default=None, help="prefix of OUT.json / OUT.md / OUT.png (default faithfulness_S)")
    add_env_argument(parser, ["road_engine=fast"])
    parser.add_argument("--json", action="store_true", help="end with the report as one JSON line")


def targets(report: dict[str, Any]) -> dict[str, Any]:
    """Issue 25's two faithfulness targets for ``lrp-ref``, measured against this report."""
    methods = report["methods"]
    ref, ig = methods["lrp-ref"], methods["integrated_gradients"]
    share = ref["deletion_aopc"] / ig["deletion_aopc"] if ig["deletion_aopc"] > 0 else float("nan")
    return {
        "lrp_ref_deletion_vs_ig": round(share, 3),
        "deletion_met": bool(share >= TARGET_SHARE_OF_IG),
        "lrp_ref_top_is_zero": ref["top_is_zero"],
        "zero_input_share": report["zero_input_share"],
        "top_zero_met": bool(ref["top_is_zero"] <= report["zero_input_share"]),
    }


def markdown(report: dict[str, Any], command: str) -> str:
    from agrl_ros.faithfulness import DELETION_STEPS, markdown_table, top_feature_table

    t = report["targets"]
    residual = report["residual"]
    return "\n".join(
        [
            f"# Faithfulness of the attributions: {report['scenario']}",
            "",
            f"`{command}`",
            "",
            f"Policy `{report['checkpoint']}`, {report['states']} real states (the policy driving, episode seeds "
            f"from {report['seed']}); inputs exactly 0: {100 * report['zero_input_share']:.0f} % of all. Relevance "
            f"of the greedy action; deletion / insertion over k = 1…{DELETION_STEPS} features, most relevant first "
            "(agrl_ros/faithfulness.py says how each figure is made).",
            "",
            markdown_table(report),
            "",
            top_feature_table(report),
            "",
            f"Issue 25's targets for `lrp-ref`: deletion AOPC {100 * t['lrp_ref_deletion_vs_ig']:.0f} % of "
            f"IntegratedGradients' (target ≥ {100 * TARGET_SHARE_OF_IG:.0f} %: "
            f"{'met' if t['deletion_met'] else 'missed'}); top feature a zero input in "
            f"{100 * t['lrp_ref_top_is_zero']:.0f} % of states against {100 * t['zero_input_share']:.0f} % zero inputs "
            f"({'met' if t['top_zero_met'] else 'missed'}).",
            "",
            "Residual |Q − Σ relevance − Q(x₀)| / |Q| of the greedy action (what ε absorbed): "
            + "; ".join(
                f"`{rule}` p50 {r['p50']:.1e}, p99 {r['p99']:.1e}, max {r['max']:.1e}" for rule, r in residual.items()
            )
            + ".",
            "",
            "Q(x₀) of the empty road, per action: " + ", ".join(f"{q:.3f}" for q in report["reference_q"]) + ".",
            "",
            "Exploration under each rule (D_a, eq. 21, at Table 1's perturbation; exploration keeps `lrp`): "
            + "; ".join(
                f"`{rule}` median max_a D_a {e['median_max_attribution_change']:.3g}, its pick the greedy action in "
                f"{100 * e['pick_is_greedy']:.0f} % of states"
                for rule, e in report["exploration"].items()
                if rule != "same_pick"
            )
            + f"; the two rules pick the same action in {100 * report['exploration']['same_pick']:.0f} % of states.",
            "",
        ]
    )


def main(args: argparse.Namespace) -> int:
    import torch

    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.commands._args import UsageError, env_overrides
    from agrl_ros.commands.prior import collect_states
    from agrl_ros.faithfulness import evaluate, markdown_table, plot_curves
    from agrl_ros.models import PAEKAN

    torch.set_num_threads(1)
    path = args.checkpoint or shipped_policy_path(args.scenario or "lane-change")
    ckpt = load_checkpoint(path)  # a CheckpointError is one line at the CLI boundary
    if args.scenario and ckpt.scenario != args.scenario:
        raise UsageError(f"{path} is a {ckpt.scenario} policy, not a {args.scenario} one")
    if not isinstance(ckpt.model, PAEKAN):
        raise UsageError(f"{path}: LRP-KAN needs a PAE-KAN policy, this is a {ckpt.config['kind']} network")
    env = env_overrides(ckpt.scenario, args.env)
    states = collect_states(ckpt, args.states, args.seed, env)
    report = {"scenario": ckpt.scenario, "checkpoint": str(args.checkpoint or "shipped"), "seed": args.seed}
    report |= evaluate(ckpt.model, states, ckpt.feature_names, seed=args.seed)
    report["targets"] = targets(report)
    out = Path(args.out or f"faithfulness_{ckpt.scenario}")
    out.parent.mkdir(parents=True, exist_ok=True)
    files = {kind: out.parent / f"{out.name}.{kind}" for kind in ("json", "md", "png")}
    command = "agrl " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["explain-check"] else "agrl explain-check"
    files["json"].write_text(json.dumps(report, indent=1) + "\n")
    files["md"].write_text(markdown(report, command))
    plot_curves(report, str(files["png"]), f"{ckpt.scenario}: {report['states']} real states")
    print(markdown_table(report))
    print("wrote " + ", ".join(str(f) for f in files.values()))
    if args.json:
        print(json.dumps(report))
    return 0
