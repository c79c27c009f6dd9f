"""rliable statistics over runs: IQM, mean, median, optimality gap, P(X > Y), performance profiles.

Example: ``agrl aggregate results/grid --reference docs/results/reference --out runs/aggregate`` writes
aggregate.json, aggregate.md and profiles.png. Scores are held-out test returns normalised by the reference
policies (0 = random, 1 = expert); the CIs are rliable's stratified bootstrap.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", help="folders holding run directories (with eval.json)")
    parser.add_argument("--reference", nargs="+", required=True, help="reference-policy eval files or folders")
    parser.add_argument("--out", default="runs/aggregate", help="output folder (default runs/aggregate)")


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands._args import UsageError
    from agrl_ros.report.aggregate import aggregate, markdown, normalised_scores, plot_profiles, score_matrices
    from agrl_ros.report.runs import check_runs, find_runs, load_references

    runs = find_runs(args.runs)
    check_runs(runs)
    matrices, scenarios = score_matrices(normalised_scores(runs, load_references(args.reference)))
    if not matrices:
        raise UsageError("no run with eval.json on a scenario that has random and expert references")
    result = {"scenarios": scenarios, **aggregate(matrices)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "aggregate.json").write_text(json.dumps(result, indent=1) + "\n")
    text = markdown(result, scenarios)
    (out / "aggregate.md").write_text(text + "\n")
    plot_profiles(str(out / "profiles.png"), matrices)
    print(text)
    return 0
