"""Choose a policy on validation episodes, then report it and the expert on held-out test episodes.

``agrl select results/study_ablation/lane-change --method agrl --validation 20 --test 100 --out runs/select``
plays every run's ``last.pt`` (of ``--method``) on validation episodes (``seeds.validation_seed``), picks the best
mean return (ties: fewer collisions), and plays only the pick and the expert on ``--test`` test episodes
(``seeds.held_out_seed``, those of ``agrl eval``), which took no part in the choice. The scenario config is the
one the runs were trained on (their run.json, e.g. the road engine) unless ``--env`` overrides it. Writes
``select_<scenario>.json`` and ``.md`` into OUT; ``--json`` prints the result (without per-episode rows) last.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from agrl_ros.commands._args import at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dirs", nargs="+", help="run directories, or folders holding them (each with last.pt)")
    parser.add_argument("--method", default=None, help="only the runs of this method (e.g. agrl)")
    parser.add_argument("--validation", type=at_least(1), default=20, help="validation episodes per candidate")
    parser.add_argument("--test", type=at_least(1), default=100, help="test episodes of the pick and the expert")
    parser.add_argument("--validation-seed", type=at_least(0), default=0, help="picks the validation episodes")
    parser.add_argument("--test-seed", type=at_least(0), default=0, help="picks the test episodes (as agrl eval)")
    parser.add_argument(
        "--env", nargs="*", default=None, metavar="KEY=VALUE", help="scenario config (default: the runs' own)"
    )
    parser.add_argument("--out", default="runs/select", help="folder for select_<scenario>.json and .md")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object (last line)")


def main(args: argparse.Namespace) -> int:
    import torch

    from agrl_ros.commands._args import UsageError, env_overrides
    from agrl_ros.report.selection import find_candidates, markdown, select

    torch.set_num_threads(1)
    candidates = find_candidates(args.dirs, args.method)
    if not candidates:
        what = f" of method {args.method}" if args.method else ""
        raise UsageError(f"no run directory{what} with run.json and last.pt under {' '.join(args.dirs)}")
    env = None if args.env is None else env_overrides(candidates[0].scenario, args.env)
    result = select(
        candidates,
        args.validation,
        args.test,
        args.validation_seed,
        args.test_seed,
        env,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"select_{result['scenario']}.json").write_text(json.dumps(result, indent=1) + "\n")
    text = markdown(result)
    (out / f"select_{result['scenario']}.md").write_text(text)
    print(text)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "per_episode"}))
    return 0
