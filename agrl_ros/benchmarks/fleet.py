"""Fleet over DDS: trainer ingest and actor decisions/s for N actors, and proof that no transition is lost.

For each N in ``--actors`` (default 1 2 4) one ``agrl fleet`` run (``agrl_ros.commands.fleet.run_fleet``) of
``--steps-per-actor`` decisions per actor: fleet decisions/s (sum over actors of steps / their episodes' wall
time), trainer ingest (transitions/s while they flow, from the trainer's latched counts), and per actor the
replay transitions published (the bridges' episode counts) against those received by the trainer. Then the
learner's own limit: a burst of ``--burst`` transitions published back to back at one trainer, with the rate
it took them at and how many arrived (replay is reliable keep-all: once DDS holds all it can, publishing waits
for the trainer, so a burst is slowed, not cut; the trainer still counts any gap in the step numbers).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--steps-per-actor", type=int, default=300)
    parser.add_argument("--burst", type=int, default=3000, help="transitions of the ingest-limit burst (0 = skip)")
    parser.add_argument("--method", default="agrl", help="the trainer's method (any of agrl_ros.hyperparams)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def burst_ingest(n: int, method: str) -> dict[str, Any]:
    """Publish ``n`` lane-change transitions back to back at a fresh trainer; its ingest rate and losses."""
    from agrl_ros.nodes.client import AgrlClient
    from agrl_ros.nodes.common import publish_waiting, publisher
    from agrl_ros.nodes.processes import NodeProcesses
    from msg_spec import StepKey, TransitionCodec, decode_json, encode_json, feature_names, spec_payload

    features = feature_names("lane-change")
    codec = TransitionCodec(len(features), 3)
    rng = np.random.default_rng(0)
    ns = "/agrl_burst"
    with AgrlClient(ns, name="agrl_bench_burst") as client, NodeProcesses() as procs:
        status = client.collect("trainer_status")
        params = {"method": method, "checkpoint_every": 10 * n, "checkpoint_dir": str(procs.log_dir)}
        procs.start("trainer_node", params, namespace=ns)
        spec = publisher(client.node, "spec")
        replay = publisher(client.node, "replay")
        if not client.spin_until(lambda: replay.get_subscription_count() > 0, 300.0):
            raise RuntimeError(f"no trainer subscribed: {procs.log('trainer_node')[-1000:]}")
        spec.publish(encode_json(spec_payload("lane-change", features, ("lane_left", "lane_keep", "lane_right"))))
        client.spin_until(lambda: False, 1.0)
        obs = rng.uniform(-1, 1, (n + 1, len(features)))
        messages = [
            codec.encode_transition(StepKey(0, i, i, 0), obs[i], int(i % 3), 0.5, obs[i + 1], False, False)
            for i in range(n)
        ]
        sent = time.perf_counter()
        waited = sum(publish_waiting(client.node, replay, msg, "the trainer is behind") for msg in messages)
        publish_s = time.perf_counter() - sent

        def counts() -> dict[str, int]:
            actors = decode_json(status[-1]).get("actors", {}) if status else {}
            return next(iter(actors.values()), {"received": 0, "lost": 0})

        last, quiet_since, done_at = -1, time.perf_counter(), sent
        while time.perf_counter() - quiet_since < 3.0:  # until the trainer has taken all it will take
            client.executor.spin_once(timeout_sec=0.05)
            c = counts()
            if c["received"] + c.get("lost", 0) != last:
                last, quiet_since, done_at = c["received"] + c.get("lost", 0), time.perf_counter(), time.perf_counter()
        c = counts()
    taken = done_at - sent
    return {
        "burst": n,
        "publish_s": publish_s,
        "backpressure_s": waited,
        "received": c["received"],
        "lost_counted": c.get("lost", 0),
        "missing": n - c["received"],
        "ingest_per_s": c["received"] / taken if taken > 0 else 0.0,
    }


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands.fleet import problems, run_fleet

    runs = []
    for n in args.actors:
        print(f"fleet of {n}: {n} x {args.steps_per_actor} decisions ...", file=sys.stderr, flush=True)
        result = run_fleet(
            n,
            "lane-change",
            args.method,
            n * args.steps_per_actor,
            out=f"/tmp/agrl-bench-fleet-{n}",
            checkpoint_every=max(100, args.steps_per_actor),
            progress=False,
        )
        result["problems"] = problems(result)
        runs.append(result)
        print(
            f"  N = {n}: {result['fleet_decisions_per_s']:.1f} decisions/s over the fleet "
            f"({result['fleet_decisions_per_s'] / n:.1f} per actor), trainer ingest "
            f"{result['trainer_ingest_per_s']:.1f} transitions/s, {result['received']} of {result['published']} "
            f"transitions received ({result['lost']} lost), {result['fallbacks']} fallbacks, "
            f"{result['updates']} updates"
        )
    out: dict[str, Any] = {"runs": runs}
    if args.burst:
        burst = burst_ingest(args.burst, args.method)
        out["burst"] = burst
        print(
            f"learner limit: a burst of {burst['burst']} transitions (published in {burst['publish_s']:.2f} s, "
            f"{burst['backpressure_s']:.2f} s of it waiting for the trainer) was "
            f"taken at {burst['ingest_per_s']:.0f} transitions/s; {burst['received']} received, "
            f"{burst['lost_counted']} counted lost by the trainer, {burst['missing']} missing"
        )
    out["zero_lost"] = all(r["lost"] == 0 for r in runs)
    if args.json:
        print(json.dumps(out))
    bad = [f"N = {r['actors']}: {p}" for r in runs for p in r["problems"]]
    for line in bad:
        print(f"agrl bench fleet: {line}", file=sys.stderr)
    return 1 if bad else 0
