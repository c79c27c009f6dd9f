"""Train one method on one scenario (paper §5): writes episodes.csv, TensorBoard scalars and checkpoints.

Example: ``agrl train --scenario lane-change --method kan-idrl --seed 0 --episodes 60 --out runs/kan0``.
``--resume`` continues an interrupted run from its last checkpoint, with its replay buffer.
"""

from __future__ import annotations

import argparse
import json

from agrl_ros.commands._args import (
    SEED_HELP,
    add_env_argument,
    add_set_argument,
    at_least,
    env_overrides,
    methods_epilog,
    train_overrides,
)
from agrl_ros.hyperparams import METHODS, SCENARIOS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="lane-change", help="paper §4 scenario")
    parser.add_argument(
        "--method", choices=list(METHODS), default="agrl", metavar="METHOD", help="what to train (listed below)"
    )
    parser.add_argument("--seed", type=int, default=0, help=SEED_HELP)
    parser.add_argument("--episodes", type=at_least(1), default=None, help="default: Table 2's count for the scenario")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument(
        "--prior",
        default=None,
        help="global prior file (agrl prior) for the gated AGRL methods; default: the one shipped for the scenario",
    )
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt and its replay buffer")
    parser.add_argument("--force", action="store_true", help="start afresh in an OUT that holds a run (deletes it)")
    parser.add_argument("--checkpoint-every", type=at_least(1), default=10, help="episodes between checkpoints")
    parser.add_argument(
        "--max-steps",
        type=at_least(1),
        default=None,
        help="also stop after the episode in which this many decisions are reached",
    )
    add_env_argument(parser)
    add_set_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.epilog = methods_epilog()


def main(args: argparse.Namespace) -> int:
    import shutil
    import sys
    from pathlib import Path

    from agrl_ros.checkpoint import shipped_prior_path
    from agrl_ros.commands._args import UsageError
    from agrl_ros.hyperparams import method_spec
    from agrl_ros.training import train

    env, settings = env_overrides(args.scenario, args.env), train_overrides(args.set)
    prior = args.prior
    if method_spec(args.method).prior and not prior and not args.resume:
        prior = str(shipped_prior_path(args.scenario))  # a CheckpointError (none shipped) names the scenario
        print(
            f"agrl train: --method {args.method} starts from the shipped prior {prior} (--prior for another; "
            "`agrl prior` makes one from a KAN-IDRL run)",
            file=sys.stderr,
        )
    if prior and not Path(prior).is_file():
        raise UsageError(f"--prior {prior}: no such file")
    out = Path(args.out)
    if (out / "run.json").exists() and not args.resume:
        if not args.force:
            raise UsageError(f"--out {out} already holds a run: add --resume to continue it or --force to replace it")
        shutil.rmtree(out)
    summary = train(
        args.scenario,
        args.method,
        args.seed,
        args.out,
        episodes=args.episodes,
        prior=prior,
        resume=args.resume,
        env_config=env,
        checkpoint_every=args.checkpoint_every,
        max_steps=args.max_steps,
        progress=not args.no_progress,
        **settings,
    )
    print(json.dumps(summary))
    return 0
