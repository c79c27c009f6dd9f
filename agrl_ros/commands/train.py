"""Train one method on one scenario (paper §5): writes episodes.csv, TensorBoard scalars and checkpoints.

Example: ``agrl train --scenario lane-change --method kan-idrl --seed 0 --episodes 60 --out runs/kan0``.
``--resume`` continues an interrupted run from its last checkpoint, with its replay buffer.
``--seeds 0-15`` trains 16 seeds in one process (the seed-batched learner, agrl_ros/batched.py): one run
directory per seed, OUT/METHOD-sSEED, each the run ``--seed`` would make on the same engine and update path.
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
    parser.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        metavar="LIST",
        help="train these seeds together, e.g. 0-15 or 0,3,7 (OUT/METHOD-sSEED each); default: --seed alone",
    )
    parser.add_argument(
        "--update",
        choices=("auto", "torch", "fused"),
        default="auto",
        help=(
            "with --seeds: the update path (auto: one fused step for all seeds of a KAN method or of dqn, ddqn, "
            "dueling and simhash; torch for rnd and icm)"
        ),
    )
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


def _seed_list(text: str) -> list[int]:
    """``0-15``, ``0,3,7`` or a mix (``0-3,8``): distinct non-negative seeds in the order given."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            first, _, last = part.partition("-")
            seeds += list(range(int(first), int(last) + 1)) if last else [int(first)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seeds like 0-15 or 0,3,7") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: expected distinct non-negative seeds")
    return seeds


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
    outs = [out] if args.seeds is None else [out / f"{args.method}-s{s}" for s in args.seeds]
    held = [o for o in outs if (o / "run.json").exists()]
    if held and not args.resume:
        if not args.force:
            raise UsageError(
                f"--out {held[0]} already holds a run: add --resume to continue it or --force to replace it"
            )
        for o in held:
            shutil.rmtree(o)
    common = dict(
        episodes=args.episodes,
        prior=prior,
        resume=args.resume,
        env_config=env,
        checkpoint_every=args.checkpoint_every,
        max_steps=args.max_steps,
        progress=not args.no_progress,
        **settings,
    )
    if args.seeds is None:
        print(json.dumps(train(args.scenario, args.method, args.seed, out, **common)))
        return 0
    from agrl_ros.batched import train_seeds

    for summary in train_seeds(args.scenario, args.method, args.seeds, outs, update=args.update, **common):
        print(json.dumps(summary))
    return 0
