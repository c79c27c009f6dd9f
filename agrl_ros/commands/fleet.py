"""Run a fleet on this machine: N actors (sim bridge + decision node) feeding one online trainer over DDS.

``agrl fleet --actors 2 --scenario lane-change --method agrl --steps 2000`` starts the nodes of
``agrl_ros.nodes.fleet.plan`` as processes (the launch file starts the same ones with ``actors:=N``), runs
``--steps`` decisions split over the actors, lets the trainer take every transition still in flight and
announce its final checkpoint, waits until every decision node runs it, stops the fleet and prints per actor: replay
transitions published, received by the trainer, lost, decisions/s, reloads and fallbacks. It exits 1 if a
transition was lost or an answer was a fallback: a fleet whose learner falls behind is reported, not hidden.
ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE are set for this run (LOCALHOST, per run) unless already set.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from msg_spec import SCENARIOS

DRAIN_S = 30.0  # after the last bridge is done, wait at most this long for the trainer to take what is in flight


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agrl_ros.commands._args import (
        SEED_HELP,
        add_env_argument,
        add_set_argument,
        at_least,
        methods_epilog,
        ros_namespace,
    )
    from agrl_ros.hyperparams import METHODS

    parser.add_argument("--actors", type=at_least(1), default=2, help="actor pairs (bridge + decision node)")
    parser.add_argument("--scenario", default="lane-change", choices=SCENARIOS, help="paper §4 scenario")
    parser.add_argument(
        "--method", default="agrl", choices=list(METHODS), metavar="METHOD", help="the trainer's method (listed below)"
    )
    parser.add_argument(
        "--steps",
        type=at_least(1),
        default=2000,
        help="decisions of the whole fleet, split evenly over the actors (each finishes its episode)",
    )
    parser.add_argument("--seed", type=int, default=0, help=SEED_HELP)
    parser.add_argument(
        "--namespace", type=ros_namespace, default="/agrl", help="the fleet's namespace; actors are <ns>/actor<i>"
    )
    parser.add_argument("--out", default="runs/fleet", help="the trainer's checkpoint directory")
    parser.add_argument("--checkpoint-every", type=at_least(1), default=500, help="transitions between checkpoints")
    parser.add_argument("--prior", default="", help="prior for the gated methods (default: the shipped one)")
    add_set_argument(parser, old="--agent")
    add_env_argument(parser, ["road_engine=fast"])
    parser.add_argument("--timeout", type=float, default=3600.0, help="give up after this long [s]")
    parser.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    parser.epilog = methods_epilog()


def run_fleet(
    actors: int,
    scenario: str,
    method: str,
    steps: int,
    seed: int = 0,
    namespace: str = "/agrl",
    out: str | Path = "runs/fleet",
    checkpoint_every: int = 500,
    prior: str = "",
    settings: dict[str, Any] | None = None,
    env: dict[str, Any] | None = None,
    timeout: float = 3600.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Start the fleet, run it to ``steps`` decisions, drain and stop it; the per-actor and total figures."""
    from tqdm import tqdm

    from agrl_ros.commands._nodes import child_failure
    from agrl_ros.nodes.client import AgrlClient
    from agrl_ros.nodes.common import subscription
    from agrl_ros.nodes.fleet import actor_namespaces, plan
    from agrl_ros.nodes.processes import NodeProcesses, ensure_ros_env
    from msg_spec import decode_json

    ensure_ros_env()
    namespace = "/" + namespace.strip("/")
    per_actor = math.ceil(steps / actors)
    learner = {
        "checkpoint_dir": str(Path(out).resolve()),
        "checkpoint_every": checkpoint_every,
        "settings": json.dumps(settings or {}),
        **({"prior": prior} if prior else {}),
    }
    bridge = {
        "env": json.dumps({"road_engine": "fast", **(env or {})}),
        # the trainer and this process both count each actor's episodes; 300 s: 2 cores, N torch imports
        "wait_for_subscribers": ["episode:2", "replay"],
        "wait_for_decider_s": 300.0,
    }
    nodes = plan(actors, namespace, scenario, method, seed, steps_per_actor=per_actor, bridge=bridge, learner=learner)
    names = actor_namespaces(namespace, actors)
    events: dict[str, list[dict[str, Any]]] = {ns: [] for ns in names}
    policies: dict[str, list[dict[str, Any]]] = {ns: [] for ns in names}
    statuses: dict[str, list[Any]] = {ns: [] for ns in names}
    received_at: list[tuple[float, int]] = []  # (time, transitions received by the trainer in all)
    started = time.perf_counter()
    with AgrlClient(namespace, name="agrl_fleet") as client, NodeProcesses() as procs:
        trainer_status = client.collect("trainer_status")
        checkpoints = client.collect("checkpoint")
        for ns in names:
            subscription(client.node, "episode", lambda m, ns=ns: events[ns].append(decode_json(m)), under=ns)
            subscription(client.node, "policy", lambda m, ns=ns: policies[ns].append(decode_json(m)), under=ns)
            subscription(client.node, "status", statuses[ns].append, under=ns)
        order = sorted(nodes, key=lambda n: n.executable != "trainer_node")  # the learner first: it is slowest to start
        for node in order:
            procs.start(node.executable, node.params, label=node.label, namespace=node.namespace, remap=node.remap)

        def trainer_counts() -> dict[str, Any]:
            return decode_json(trainer_status[-1]) if trainer_status else {}

        def alive() -> bool:
            return all(p.poll() in (None, 0) for p in procs.procs.values())

        bar = tqdm(
            total=per_actor * actors, unit="step", desc=f"fleet x{actors}", disable=not progress, file=sys.stderr
        )

        def done() -> bool:
            received = sum(a["received"] for a in trainer_counts().get("actors", {}).values())
            if not received_at or received != received_at[-1][1]:
                received_at.append((time.perf_counter(), received))
                advance(bar, received)
            return all(any(e["event"] == "done" for e in events[ns]) for ns in names)

        client.spin_until(done, timeout, alive=alive)
        published = {ns: sum(int(e["steps"]) for e in events[ns] if e["event"] == "end") for ns in names}

        def drained() -> bool:
            done()
            counts = trainer_counts().get("actors", {})
            return all(
                counts.get(f"{ns}/replay", {}).get("received", 0) + counts.get(f"{ns}/replay", {}).get("lost", 0)
                >= published[ns]
                for ns in names
            )

        client.spin_until(drained, DRAIN_S, alive=alive)
        bar.close()

        def final_policy_everywhere() -> bool:
            """The trainer announces a final checkpoint once every bridge is done and received (while the graph
            is up: one written at shutdown could not be announced); every decision node must run it."""
            counts = trainer_counts()
            if not checkpoints or counts.get("last_checkpoint_step") != counts.get("transitions"):
                return False
            final = decode_json(checkpoints[-1])["path"]
            return all(policies[ns] and policies[ns][-1]["path"] == final for ns in names)

        if trainer_counts().get("updates", 0) > 0:
            client.spin_until(final_policy_everywhere, DRAIN_S, alive=alive)
        failed = {label: p.poll() for label, p in procs.procs.items() if p.poll() not in (None, 0)}
        failures = {label: child_failure(procs, label, code) for label, code in failed.items()}
        procs.stop(next(n.label for n in nodes if n.executable == "trainer_node"))
        client.spin_until(lambda: False, 0.5)  # the decision nodes' last status
        final = trainer_counts()
        final_checkpoint = decode_json(checkpoints[-1])["path"] if checkpoints else None
    wall = time.perf_counter() - started
    per = {}
    for ns in names:
        counts = final.get("actors", {}).get(f"{ns}/replay", {})
        ends = [e for e in events[ns] if e["event"] == "end"]
        run_wall = sum(float(e["wall_s"]) for e in ends)
        status = decode_json(statuses[ns][-1]) if statuses[ns] else {}
        per[ns] = {
            "published": published[ns],
            "received": int(counts.get("received", 0)),
            "lost": published[ns] - int(counts.get("received", 0)),
            "gaps": int(counts.get("lost", 0)),
            "rejected": int(counts.get("rejected", 0)),
            "episodes": len(ends),
            "decisions_per_s": published[ns] / run_wall if run_wall else 0.0,
            "policy_reloads": int(policies[ns][-1]["reloads"]) if policies[ns] else 0,
            "policy": policies[ns][-1]["path"] if policies[ns] else None,
            "fallbacks": int(status.get("fallbacks", 0)),
            "decision_status": bool(status),
        }
    # ingest while transitions flow: from the first status that counted any to the last change
    flowing = [(t, n) for t, n in received_at if n > 0]
    ingest_span = flowing[-1][0] - flowing[0][0] if len(flowing) > 1 else 0.0
    ingest = (flowing[-1][1] - flowing[0][1]) / ingest_span if ingest_span > 0 else 0.0
    total_received = sum(p["received"] for p in per.values())
    return {
        "actors": actors,
        "scenario": scenario,
        "method": method,
        "steps_per_actor": per_actor,
        "per_actor": per,
        "published": sum(p["published"] for p in per.values()),
        "received": total_received,
        "lost": sum(p["lost"] for p in per.values()),
        "fallbacks": sum(p["fallbacks"] for p in per.values()),
        "trainer_ingest_per_s": ingest,
        "fleet_decisions_per_s": sum(p["decisions_per_s"] for p in per.values()),
        "updates": int(final.get("updates", 0)),
        "trainer_transitions": int(final.get("transitions", 0)),
        "final_checkpoint": final_checkpoint,
        "wall_s": wall,
        "failed": failed,
        "failures": failures,
        "logs": str(procs.log_dir),
    }


def advance(bar: Any, received: int) -> None:
    """Move the bar to ``received`` transitions. Each actor finishes the episode in which it reaches its share of
    ``--steps``, so the fleet ends past its target: the total grows with the count rather than be overshot."""
    if received > bar.total:
        bar.total = received
    bar.update(received - bar.n)


def print_summary(result: dict[str, Any]) -> None:
    for ns, p in result["per_actor"].items():
        print(
            f"{ns}: published {p['published']}, received {p['received']}, lost {p['lost']}, rejected "
            f"{p['rejected']}, {p['decisions_per_s']:.1f} decisions/s, {p['policy_reloads']} policy reloads, "
            f"{p['fallbacks']} fallbacks"
        )
    print(
        f"fleet of {result['actors']}: {result['fleet_decisions_per_s']:.1f} decisions/s, trainer ingest "
        f"{result['trainer_ingest_per_s']:.1f} transitions/s, {result['updates']} updates, {result['lost']} lost "
        f"of {result['published']}, {result['fallbacks']} fallbacks, {result['wall_s']:.0f} s"
    )


def problems(result: dict[str, Any]) -> list[str]:
    """What makes a fleet run a failure: a node that died, a lost transition, a fallback, a missed reload."""
    failures = result.get("failures", {})
    out = [failures.get(label, f"{label} exited with status {code}") for label, code in result["failed"].items()]
    out += [f"{ns}: {p['lost']} transitions lost" for ns, p in result["per_actor"].items() if p["lost"]]
    out += [f"{ns}: {p['fallbacks']} lane-keep fallbacks" for ns, p in result["per_actor"].items() if p["fallbacks"]]
    out += [
        f"{ns}: no decision-node status (fallbacks unknown)"
        for ns, p in result["per_actor"].items()
        if not p["decision_status"]
    ]
    if result["updates"]:
        out += [
            f"{ns}: runs {p['policy']}, not the final checkpoint {result['final_checkpoint']}"
            for ns, p in result["per_actor"].items()
            if p["policy"] != result["final_checkpoint"]
        ]
    return out


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands._args import UsageError, env_overrides, train_overrides

    if args.prior and not Path(args.prior).is_file():
        raise UsageError(f"--prior {args.prior}: no such file")

    result = run_fleet(
        args.actors,
        args.scenario,
        args.method,
        args.steps,
        args.seed,
        args.namespace,
        args.out,
        args.checkpoint_every,
        args.prior,
        train_overrides(args.set),
        env_overrides(args.scenario, args.env),
        args.timeout,
    )
    print_summary(result)
    if args.json:
        print(json.dumps(result))
    if result["updates"] == 0 and not result["failed"]:
        print(
            f"agrl fleet: warning: no gradient update in {result['trainer_transitions']} transitions: the policy is "
            "untrained; raise --steps or --set learning_starts=N",
            file=sys.stderr,
        )
    wrong = problems(result)
    for line in wrong:
        print(f"agrl fleet: {line}", file=sys.stderr)
    return 1 if wrong else 0
