"""LRP-KAN relevance of every recorded observation in a bag: the decision kernel's batch mode, offline.

``agrl attribute runs/bag1 --out runs/bag1_relevance.npz`` reads ``<namespace>/observation`` from a bag
(``agrl record``), runs a PAE-KAN policy over all its states in batches (``inference.make_engine``: the fused
kernel, else the NumPy path), and writes an ``.npz``: ``states [N, F]``, ``q [N, A]``, ``relevance [N, A, F]``
(eq. 12–13 for every action, or with ``--attribution lrp-ref`` the reference-point rule against the empty road),
``residual [N, A]`` (relevance + residual = Q), the rule and its reference, each state's ``episode`` / ``step`` /
``stamp_ns``, and the feature and action names. The policy is ``--policy`` or the one shipped for the bag's
scenario (its ``spec`` topic names it). Observations that do not decode (malformed, out of range, the wrong
width) are counted, not attributed. Prints one JSON line: states, rejected, states/s, the rule, and the
features with the largest mean |relevance| of the greedy action.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from agrl_ros.commands._args import UsageError, at_least, ros_namespace


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="rosbag2 directory recorded with the observation topic (agrl record)")
    parser.add_argument("--out", required=True, help=".npz to write")
    parser.add_argument("--policy", help="PAE-KAN checkpoint (default: the one shipped for the bag's scenario)")
    parser.add_argument("--namespace", type=ros_namespace, default="/agrl", help="namespace of the recorded loop")
    parser.add_argument("--batch", type=at_least(1), default=4096, help="states per kernel call")
    parser.add_argument(
        "--attribution",
        choices=("lrp", "lrp-ref"),
        default="lrp",
        help="relevance rule: lrp (the paper's eq. 12-13) or lrp-ref (against the empty road; docs/attribution.md)",
    )


def read_bag_once(bag: str | Path, obs_topic: str, spec_topic: str) -> tuple[dict[str, Any] | None, list[Any]]:
    """(the last ``spec`` recorded, or None; the observation messages, undecoded), in one pass over the bag."""
    from agrl_ros.recording import RecordingError, read_bag
    from msg_spec import SpecError, decode_spec

    spec, observations = None, []
    for message in read_bag(bag, [obs_topic, spec_topic]):
        if message.topic == obs_topic:
            observations.append(message)
            continue
        try:
            spec = decode_spec(message.decode())
        except (RecordingError, SpecError) as err:
            raise UsageError(f"{bag}: unreadable {spec_topic}: {err}") from None
    return spec, observations


def decode_observations(messages: list[Any], n_features: int) -> tuple[list[Any], np.ndarray, int, str]:
    """(step keys with their bag time, states [N, F], rejected count, the first rejection's reason)."""
    from agrl_ros.recording import RecordingError
    from msg_spec import ObservationCodec, SpecError

    codec = ObservationCodec(n_features)
    keys, states, rejected, first = [], [], 0, ""
    for message in messages:
        try:
            key, body = codec.decode(message.decode())
        except (RecordingError, SpecError) as err:
            rejected, first = rejected + 1, first or str(err)
            continue
        keys.append((key, message.timestamp_ns))
        states.append(body)
    return keys, np.asarray(states, np.float32).reshape(-1, n_features), rejected, first


def main(args: argparse.Namespace) -> int:
    from agrl_ros.attribution import rule_reference
    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.inference import make_engine
    from agrl_ros.models import PAEKAN
    from agrl_ros.recording import RecordingError, bag_topics
    from msg_spec import TOPICS, spec_mismatch

    obs_topic, spec_topic = TOPICS["observation"].name(args.namespace), TOPICS["spec"].name(args.namespace)
    try:
        spec, messages = read_bag_once(args.bag, obs_topic, spec_topic)
        if args.policy is None and spec is None:
            raise UsageError(f"{args.bag} has no {spec_topic} to name its scenario: pass --policy")
        ckpt = load_checkpoint(args.policy or shipped_policy_path(spec["scenario"]))
        if not isinstance(ckpt.model, PAEKAN):
            raise UsageError(f"{args.policy}: LRP-KAN needs a PAE-KAN policy, this is a {ckpt.config['kind']} network")
        problem = spec and spec_mismatch(spec, ckpt.scenario, ckpt.feature_names, ckpt.action_names)
        if problem:
            raise UsageError(f"{args.bag} was recorded from another scenario or layout than the policy: {problem}")
        keys, states, rejected, first = decode_observations(messages, len(ckpt.feature_names))
        if not len(states):
            why = f", first: {first}" if first else ""
            raise UsageError(
                f"{args.bag}: no usable {obs_topic} messages ({rejected} rejected{why}); its topics: "
                f"{sorted(bag_topics(args.bag))}"
            )
    except RecordingError as err:
        raise UsageError(f"cannot read the recording: {err}") from None

    engine = make_engine(ckpt.model)
    reference = rule_reference(args.attribution, ckpt.feature_names)
    started = time.perf_counter()
    traces = [engine(states[i : i + args.batch], reference) for i in range(0, len(states), args.batch)]
    elapsed = time.perf_counter() - started
    q = np.concatenate([t.q for t in traces])
    relevance = np.concatenate([t.relevance for t in traces])

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out,
        states=states,
        q=q,
        relevance=relevance,
        residual=np.concatenate([t.residual for t in traces]),
        attribution=np.array(args.attribution),
        reference=np.zeros(0, np.float32) if reference is None else reference,
        episode=np.array([k.episode for k, _ in keys], np.int64),
        step=np.array([k.step for k, _ in keys], np.int64),
        stamp_ns=np.array([k.sec * 1_000_000_000 + k.nanosec for k, _ in keys], np.int64),
        bag_time_ns=np.array([t for _, t in keys], np.int64),
        feature_names=np.array(ckpt.feature_names),
        action_names=np.array(ckpt.action_names),
    )
    greedy = relevance[np.arange(len(q)), q.argmax(1)]  # [N, F]: each state's relevance for its greedy action
    mean_abs = np.abs(greedy).mean(0)
    top = np.argsort(mean_abs)[::-1][:8]
    print(
        json.dumps(
            {
                "out": str(out),
                "states": int(len(states)),
                "rejected": rejected,
                "engine": type(engine).__name__,
                "states_per_s": round(len(states) / elapsed) if elapsed > 0 else None,
                "policy": str(args.policy or "shipped"),
                "attribution": args.attribution,
                "top_features": [[ckpt.feature_names[i], round(float(mean_abs[i]), 5)] for i in top],
            }
        )
    )
    return 0
