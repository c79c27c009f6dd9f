"""Train one method on one scenario (paper §5): writes episodes.csv, TensorBoard scalars and checkpoints.

Example: ``agrl train --scenario lane-change --method kan-idrl --seed 0 --episodes 60 --out runs/kan0``.
``--resume`` continues an interrupted run from its last checkpoint, with its replay buffer.
"""

from __future__ import annotations

import argparse
import json

from agrl_ros.hyperparams import METHODS, SCENARIOS


def parse_assignments(items: list[str]) -> dict:
    """``KEY=VALUE`` pairs; VALUE is read as JSON when it parses (numbers, true, lists), else as a string."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"expected KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="lane-change")
    parser.add_argument("--method", choices=list(METHODS), default="agrl")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=None, help="default: Table 2's count for the scenario")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--prior", default=None, help="global prior file (agrl prior) for the gated AGRL methods")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt and its replay buffer")
    parser.add_argument("--checkpoint-every", type=int, default=10, help="episodes between checkpoints")
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="also stop after the episode in which this many decisions are reached",
    )
    parser.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="scenario config overrides")
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="training setting overrides (hyperparams.TrainConfig fields, e.g. lr=1e-3)",
    )
    parser.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    from agrl_ros.training import train

    summary = train(
        args.scenario, args.method, args.seed, args.out, episodes=args.episodes, prior=args.prior,
        resume=args.resume, env_config=parse_assignments(args.env), checkpoint_every=args.checkpoint_every,
        max_steps=args.max_steps,
        progress=not args.no_progress, **parse_assignments(args.set),
    )  # fmt: skip
    print(json.dumps(summary))
    return 0
