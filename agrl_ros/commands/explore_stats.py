"""What each run's exploration did: entropy of its exploratory actions, picks equal to greedy, collisions.

Example: ``agrl explore-stats runs/grid/lane-change/agrl-s*`` prints a markdown table (``--json``: one JSON
line per run). Reads each run directory's ``exploration.npz`` (written by ``agrl train`` and ``agrl sweep``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", help="run directories (each with run.json and exploration.npz)")
    parser.add_argument("--json", action="store_true", help="one JSON line per run instead of the table")


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands._args import UsageError
    from agrl_ros.diagnostics import exploration_stats, stats_table
    from agrl_ros.run_log import EXPLORATION

    runs = [Path(r) for r in args.runs]
    missing = [str(r) for r in runs if not (r / EXPLORATION).is_file() or not (r / "run.json").is_file()]
    if missing:
        raise UsageError(
            f"no {EXPLORATION} and run.json in {', '.join(missing)} (runs trained before the log existed?)"
        )
    stats = [exploration_stats(r) for r in runs]
    if args.json:
        for s in stats:
            print(json.dumps(s))
    else:
        print(stats_table(stats))
    return 0
