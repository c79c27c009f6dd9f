"""rliable statistics over runs: IQM, mean, median, optimality gap, P(X > Y), performance profiles.

Example: ``agrl aggregate results/grid --reference docs/results/reference --out runs/aggregate`` writes
aggregate.json, aggregate.md and profiles.png. Scores are held-out test returns normalised by the reference
policies (0 = random, 1 = expert); the CIs are rliable's stratified bootstrap.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", help="folders holding run directories (with eval.json)")
    parser.add_argument("--reference", nargs="+", required=True, help="reference-policy eval files or folders")
    parser.add_argument("--out", default="runs/aggregate", help="output folder")
    parser.add_argument("--focus", default=None, help="P(X > Y) only for this method against each other one")


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands._args import UsageError
    from agrl_ros.report.aggregate import write_aggregate
    from agrl_ros.report.runs import check_runs, find_runs, load_references, split_unfinished

    runs, unfinished = split_unfinished(find_runs(args.runs))
    for run in unfinished:  # a run still under way is not a result; pooling it would bias its method's row
        print(
            f"agrl aggregate: left out {run.path} (unfinished: {len(run.rows)}/{run.budget[0]} episodes)",
            file=sys.stderr,
        )
    check_runs(runs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = write_aggregate(runs, load_references(args.reference), out, focus=args.focus)
    if text is None:
        raise UsageError("no finished run with eval.json on a scenario that has random and expert references")
    print(text)
    return 0
