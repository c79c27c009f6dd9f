"""Table 11 and Fig. 9 (paper §5.5): attribution along real approach sequences, trained vs untrained policy.

Example: ``agrl attribution-sequence --out runs/table11`` writes table11.json, table11.md and fig9_sequence.png
(the first sequence found). The trained policy is the shipped lane-change one unless ``--policy`` names a
checkpoint; the untrained networks are the same method's initial weights for seeds 0..N-1 (its prior too).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agrl_ros.commands._args import at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", default=None, help="lane-change checkpoint (default: the shipped policy)")
    parser.add_argument("--sequences", type=at_least(1), default=50, help="approach sequences to find")
    parser.add_argument("--frames", type=at_least(2), default=4, help="frames per sequence (4 as in Fig. 9)")
    parser.add_argument("--untrained-seeds", type=at_least(1), default=10, help="untrained networks")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed of the held-out episodes")
    parser.add_argument("--out", default="runs/table11", help="output folder")


def main(args: argparse.Namespace) -> int:
    from agrl_ros.agents import build_agent
    from agrl_ros.checkpoint import load_checkpoint, load_prior, shipped_policy_path, shipped_prior_path
    from agrl_ros.commands._args import UsageError
    from agrl_ros.hyperparams import method_spec
    from agrl_ros.semantic_sequence import (
        ACTION,
        find_sequences,
        markdown,
        plot_sequence,
        sequence_relevance,
        table11,
    )

    ckpt = load_checkpoint(args.policy or shipped_policy_path("lane-change"))
    if ckpt.scenario != "lane-change":
        raise UsageError(f"--policy {args.policy}: a {ckpt.scenario} policy; Fig. 9's sequence is a lane change")
    prior = load_prior(shipped_prior_path("lane-change")) if method_spec(ckpt.method).prior else None
    untrained = [
        build_agent(ckpt.method, ckpt.feature_names, ckpt.action_names, "lane-change", s, prior=prior).model.eval()
        for s in range(args.untrained_seeds)
    ]
    seqs = find_sequences(ckpt.model.eval(), args.sequences, args.frames, args.seed)
    if len(seqs.states) == 0:
        raise UsageError(f"no approach sequence of {args.frames} frames in {seqs.episodes} held-out episodes")
    # the shipped policy by its file name, not this checkout's absolute path: the output is committed and compared
    policy = str(args.policy) if args.policy else f"shipped: {shipped_policy_path('lane-change').name}"
    result = {"policy": policy, **table11(ckpt.model, untrained, seqs)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table11.json").write_text(json.dumps(result, indent=1) + "\n")
    text = markdown(result)
    (out / "table11.md").write_text(text + "\n")
    action = seqs.action_names.index(ACTION)
    first = seqs.states[:1]
    plot_sequence(
        str(out / "fig9_sequence.png"),
        sequence_relevance(ckpt.model, first, action)[0],
        sequence_relevance(untrained[0], first, action)[0],
        seqs.feature_names,
    )
    print(text)
    print(f"{result['sequences']} sequences from {result['episodes_searched']} held-out episodes; written to {out}")
    return 0
