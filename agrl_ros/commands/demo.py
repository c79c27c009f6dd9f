"""Run the closed loop over ROS 2: sim bridge and decision node as separate processes, the shipped policy.

``agrl demo --episodes 3`` starts ``sim_bridge_node`` (lane change) and ``decision_node`` (the shipped
PAE-KAN policy, greedy, attribution on, the safety supervisor enforcing its rules) as two processes talking
over loopback DDS, prints each episode's metrics and the decision latency (observation published → maneuver
received, measured by the bridge), the supervisor's counts from the decision node's status beside the
collision rate, and with ``--json`` a summary object as the last line. ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE
are set for this run (LOCALHOST, a per-run domain) unless already set.

It fails (exit 1) rather than report a success it did not have: a node that exits ends the run with that
node's error, a policy that does not fit the scenario is refused by the decision node at start, and lane-keep
fallbacks (observations the policy did not decide) are counted from the decision node's status and fail it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from agrl_ros.supervisor import MODES
from msg_spec import SCENARIOS

DEFAULT_ENV = {"road_engine": "fast"}  # sim_bridge's fast road engine: the same scenario, several times faster


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agrl_ros.commands._args import add_env_argument, at_least

    parser.add_argument("--episodes", type=at_least(1), default=3, help="episodes the bridge runs")
    parser.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    parser.add_argument("--scenario", default="lane-change", choices=SCENARIOS, help="paper §4 scenario")
    parser.add_argument("--checkpoint", default="", help="policy checkpoint (default: the scenario's shipped policy)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bridge's episodes and of exploration")
    parser.add_argument("--explore", action="store_true", help="attribution-guided exploration instead of greedy")
    parser.add_argument(
        "--supervisor",
        default="enforce",
        choices=MODES,
        help="the decision node's safety supervisor: enforce replaces a maneuver that fails a rule by the "
        "best-ranked one that passes (the demo's default, so that a first run does not crash), monitor only "
        "reports the vetoes (the decision node's own default), off skips the rules",
    )
    add_env_argument(parser, [f"{k}={v}" for k, v in DEFAULT_ENV.items()])
    parser.add_argument("--decision-timeout", type=float, default=1.0, help="bridge's wait per maneuver [s]")
    parser.add_argument("--timeout", type=float, default=900.0, help="give up after this long [s]")


def _fmt(e: dict[str, Any]) -> str:
    p50, p99 = e.get("decision_latency_p50_ms"), e.get("decision_latency_p99_ms")
    lat = f"{p50:.2f} / {p99:.2f} ms" if p50 is not None else "n/a"
    return (
        f"episode {e['episode']}: return {e['return']:7.2f}  success {'yes' if e['success'] else 'no ':3}  "
        f"collision {'yes' if e['collision'] else 'no ':3}  avg speed {e['avg_speed']:5.1f} m/s  "
        f"steps {e['steps']:4d}  {e['steps_per_s']:5.1f} steps/s  decision latency p50/p99 {lat}  "
        f"timeouts {e['decision_timeouts']}"
    )


def summarise(ends: list[dict[str, Any]]) -> dict[str, Any]:
    lat = (
        np.concatenate([np.asarray(e.get("decision_latency_ms", []), dtype=float) for e in ends])
        if ends
        else np.zeros(0)
    )
    steps = sum(int(e["steps"]) for e in ends)
    wall = sum(float(e["wall_s"]) for e in ends)
    return {
        "episodes": len(ends),
        "success_rate": float(np.mean([bool(e["success"]) for e in ends])) if ends else 0.0,
        "collision_rate": float(np.mean([bool(e["collision"]) for e in ends])) if ends else 0.0,
        "mean_return": float(np.mean([float(e["return"]) for e in ends])) if ends else 0.0,
        "mean_avg_speed": float(np.mean([float(e["avg_speed"]) for e in ends])) if ends else 0.0,
        "steps": steps,
        "decisions_per_s": steps / wall if wall > 0 else 0.0,
        "decision_latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "decision_latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "decision_timeouts": sum(int(e["decision_timeouts"]) for e in ends),
    }


def supervisor_line(counts: dict[str, Any]) -> str:
    """``supervisor enforce: 2 vetoes, 2 replaced (target_front_gap 2), 40 into no lane``, from decision/status's
    ``supervisor`` (``no_lane``: lane changes into no lane that passed as lane keep, no vetoes)."""
    if counts.get("mode", "off") == "off" or "vetoes" not in counts:
        return f"supervisor {counts.get('mode', 'off')}"
    rules = ", ".join(f"{rule} {n}" for rule, n in sorted(counts.get("by_rule", {}).items()))
    failures = int(counts.get("failures", 0))
    return (
        f"supervisor {counts['mode']}: {counts['vetoes']} vetoes, {counts['replaced']} replaced"
        + (f" ({rules})" if rules else "")
        + f", {int(counts.get('no_lane', 0))} into no lane"
        + (f", {failures} checks failed" if failures else "")
    )


def main(args: argparse.Namespace) -> int:
    from rclpy.executors import ExternalShutdownException

    try:
        return _run(args)
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C: the nodes are stopped on the way out
        print("agrl demo: interrupted", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    from agrl_ros.commands._args import env_overrides
    from agrl_ros.commands._nodes import child_failure
    from agrl_ros.nodes.processes import NodeProcesses, ensure_ros_env

    # checked here, before any node starts (a typo is exit 2, not a bridge that exits after its start-up)
    env_config = env_overrides(args.scenario, args.env)
    ros_env = ensure_ros_env()
    from agrl_ros.nodes.client import AgrlClient
    from msg_spec import decode_json

    started = time.perf_counter()
    ends: list[dict[str, Any]] = []
    with AgrlClient(name="agrl_demo") as client, NodeProcesses() as procs:
        client.on_event = lambda e: print(_fmt(e), flush=True) if e["event"] == "end" else None
        statuses = client.collect("status")
        decider = procs.start(
            "decision_node",
            {
                "checkpoint": args.checkpoint,
                "exploration": args.explore,
                "seed": args.seed,
                "scenario": args.scenario,
                "supervisor": args.supervisor,
            },
        )
        bridge = procs.start(
            "sim_bridge_node",
            {
                "scenario": args.scenario,
                "episodes": args.episodes,
                "seed": args.seed,
                "env": json.dumps(env_config),
                "decision_timeout_s": args.decision_timeout,
                "wait_for_subscribers": ["episode"],  # this process prints the episodes: do not start without it
            },
        )
        print(
            f"agrl demo: {args.episodes} {args.scenario} episodes over ROS 2 (ROS_DOMAIN_ID "
            f"{ros_env['ROS_DOMAIN_ID']}, logs in {procs.log_dir})",
            file=sys.stderr,
            flush=True,
        )
        ends = client.wait_done(args.timeout, alive=lambda: bridge.poll() is None and decider.poll() is None)
        for label, proc in (("decision_node", decider), ("sim_bridge_node", bridge)):
            # the decision node never exits on its own; the bridge exits 0 after its episodes
            if proc.poll() is not None and (label == "decision_node" or proc.poll() != 0):
                print(f"agrl demo: {child_failure(procs, label, proc.poll())}", file=sys.stderr)
                return 1
        if bridge.poll() is None:
            procs.wait("sim_bridge_node", 5.0)
        code = bridge.poll()
        if len(ends) < args.episodes:
            print(
                f"agrl demo: only {len(ends)} of {args.episodes} episodes completed (bridge exit {code}); "
                f"bridge log tail:\n{procs.log('sim_bridge_node')[-2000:]}\ndecision node log tail:\n"
                f"{procs.log('decision_node')[-2000:]}",
                file=sys.stderr,
            )
        steps = sum(int(e["steps"]) for e in ends)
        # The decision node's counts arrive latched within its status period of a change: wait for all steps.
        client.spin_until(lambda: bool(statuses) and decode_json(statuses[-1]).get("observations", 0) >= steps, 2.0)
        status = decode_json(statuses[-1]) if statuses else {}
    summary = summarise(ends)
    summary["wall_s"] = time.perf_counter() - started
    summary["fallbacks"] = int(status.get("fallbacks", 0))
    summary["dropped_observations"] = int(status.get("dropped", 0))
    summary["rejected_maneuvers"] = sum(int(e.get("rejected_maneuvers", 0)) for e in ends)
    summary["supervisor"] = status.get("supervisor", {"mode": args.supervisor})
    p50 = summary["decision_latency_p50_ms"]
    print(
        f"{summary['episodes']} episodes: success rate {summary['success_rate']:.2f}, collision rate "
        f"{summary['collision_rate']:.2f}, {supervisor_line(summary['supervisor'])}, mean return "
        f"{summary['mean_return']:.2f}, "
        f"{summary['decisions_per_s']:.1f} decisions/s, decision latency p50 "
        f"{p50 if p50 is None else round(p50, 3)} ms, {summary['decision_timeouts']} timeouts, "
        f"{summary['fallbacks']} lane-keep fallbacks, {summary['rejected_maneuvers']} rejected "
        "maneuvers"
    )
    if args.json:
        print(json.dumps(summary))
    if not status:
        print("agrl demo: no status from the decision node: its fallbacks are unknown", file=sys.stderr)
        return 1
    if int(summary["supervisor"].get("failures", 0)):
        print(
            f"agrl demo: {summary['supervisor']['failures']} supervisor checks raised (decision node log: "
            f"{procs.log_dir})",
            file=sys.stderr,
        )
        return 1
    if summary["fallbacks"]:
        print(
            f"agrl demo: {summary['fallbacks']} of {status.get('observations')} observations were answered with "
            f"lane keep instead of the policy ({status.get('reasons')}; last: {status.get('last_fallback')})",
            file=sys.stderr,
        )
        return 1
    return 0 if summary["episodes"] == args.episodes else 1
