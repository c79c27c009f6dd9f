"""ROS 2 overhead: decision round trip across processes beside a bare rclpy echo, closed loop vs in-process.

Measured in one run, on the same machine state:
1. bare echo: a 40-value Float64MultiArray to ``echo_node`` and back (what ROS itself costs);
2. decision round trip: observation published → maneuver received from ``decision_node`` (decode,
   validation, PAE-KAN, LRP for every action at s and s̃, D_a, encode), one message in flight;
3. in-process decision time: the same ``AttributionGuidedPolicy.decide`` on the same states at the same
   pace as the probes, no ROS, until the action is known (the node publishes the maneuver then); back to
   back and to the end of the attributions, for reference;
4. closed loop: decisions/s of the bridge (``SimBridgeNode``) + decision_node over ROS against the
   in-process loop (env.step + decide) on the same env and seeds, episode by episode in turn.
Observations are real states of the scenario (collected first). Targets: round trip p50 <= 2 ms; ROS
overhead (round trip p50 - in-process p50) <= 1.5 x echo p50; closed loop over ROS >= 0.95 x in-process (issue 14).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    parser.add_argument("--probes", type=int, default=1000, help="round trips per measurement")
    parser.add_argument("--episodes", type=int, default=16, help="timed closed-loop episodes of each kind, in turn")
    parser.add_argument("--blocks", type=int, default=5, help="alternating echo / decision probe blocks")
    parser.add_argument("--duration", type=int, default=60, help="closed-loop episode length [decisions]")
    parser.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="scenario config overrides")
    parser.add_argument("--gap-ms", type=float, default=2.0, help="pause between probes (both kinds)")


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q) * 1e3)


def collect_states(env_config: dict[str, Any], n: int, seed: int = 0) -> list[np.ndarray]:
    """Observations from lane-keeping episodes of the lane-change scenario."""
    import sim_bridge

    env = sim_bridge.make("lane-change", **env_config)
    states, episode = [], 0
    obs, _ = env.reset(seed=seed)
    while len(states) < n:
        states.append(np.asarray(obs, dtype=np.float32))
        obs, _, terminated, truncated, _ = env.step(sim_bridge.SAFE_ACTION)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    env.close()
    return states


def shipped_policy() -> Any:
    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.exploration import AttributionGuidedPolicy
    from agrl_ros.nodes.common import limit_torch_threads

    limit_torch_threads()  # as the decision node does
    ck = load_checkpoint(shipped_policy_path())
    return AttributionGuidedPolicy(ck.model, ck.feature_names, "euclidean", 0)


def inprocess_decisions(policy: Any, states: list[np.ndarray], gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Times [s] of ``AttributionGuidedPolicy.decide`` on ``states``, ``gap_s`` apart (0 = back to back):
    until the action is handed over (what a decision round trip contains) and to the end (attributions too).

    Paced like the probes, this is the decision node's own computation without ROS: after an idle gap a
    core runs the same code 2.5-3x as slowly (cold caches on this VM), and that is not ROS's cost.
    """
    for s in states[:50]:
        policy.decide(s, 0.0)
    to_action, whole = [], []
    for s in states:
        t = time.perf_counter()
        policy.decide(s, 0.0, on_action=lambda *_, t=t: to_action.append(time.perf_counter() - t))
        whole.append(time.perf_counter() - t)
        if gap_s > 0:
            time.sleep(gap_s)
    return np.asarray(to_action), np.asarray(whole)


def closed_loops(policy: Any, env_config: dict[str, Any], episodes: int) -> dict[str, Any]:
    """Decisions/s of the lock-step loop over ROS and of the in-process loop, episode by episode in turn.

    The bridge is the real ``SimBridgeNode``, built in this process, so both loops step the same env object
    with the same seeds in the same process and the only difference is the decision: a round trip to
    ``decision_node`` in its own process, or ``decide`` called here. Alternating single episodes (ROS
    first in even pairs, in-process first in odd ones) cancels the machine's drift, which over a minute is
    larger than the effect measured. Pair 0 warms both up and is not timed.
    """
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from agrl_ros.nodes.sim_bridge_node import SimBridgeNode
    from msg_spec import DEFAULT_NAMESPACE

    bridge = SimBridgeNode(
        namespace=DEFAULT_NAMESPACE, parameter_overrides=[Parameter("env", value=json.dumps(env_config))]
    )
    executor = SingleThreadedExecutor()
    executor.add_node(bridge)
    env = bridge.env

    def inprocess(episode: int) -> tuple[int, float]:
        obs, _ = env.reset(seed=bridge.seed + episode)
        started, done, n = time.perf_counter(), False, 0
        while not done:
            obs, _, terminated, truncated, _ = env.step(policy.decide(obs, 0.0).action)
            done, n = terminated or truncated, n + 1
        return n, time.perf_counter() - started

    rejected = [0]

    def over_ros(episode: int) -> tuple[int, float]:
        summary = bridge.run_episode(executor, episode, 0.0)
        if summary["decision_timeouts"]:
            raise RuntimeError(f"episode {episode}: {summary['decision_timeouts']} decision timeouts")
        rejected[0] += int(summary.get("rejected_maneuvers", 0))
        return int(summary["steps"]), float(summary["wall_s"])

    totals = {"ros": [0, 0.0], "inprocess": [0, 0.0]}
    pairs = []
    try:
        bridge.wait_for_decider(executor)
        for episode in range(episodes + 1):
            runs = {"ros": over_ros, "inprocess": inprocess}
            order = ("ros", "inprocess") if episode % 2 == 0 else ("inprocess", "ros")
            rate = {}
            for name in order:
                steps, wall = runs[name](episode)
                rate[name] = steps / wall
                if episode > 0:
                    totals[name][0] += steps
                    totals[name][1] += wall
            if episode > 0:
                pairs.append(rate["ros"] / rate["inprocess"])
    finally:
        executor.remove_node(bridge)
        bridge.close()
        bridge.destroy_node()
        executor.shutdown()
    ros_rate, inproc_rate = (totals[k][0] / totals[k][1] for k in ("ros", "inprocess"))
    return {
        "ros_decisions_per_s": ros_rate,
        "inprocess_decisions_per_s": inproc_rate,
        "ros_vs_inprocess": ros_rate / inproc_rate,
        "ros_vs_inprocess_pairs": pairs,
        "ros_vs_inprocess_pair_median": float(np.median(pairs)),
        "closed_loop_steps": totals["ros"][0],
        "rejected_maneuvers": rejected[0],
    }


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands._args import parse_assignments
    from agrl_ros.nodes.processes import NodeProcesses, ensure_ros_env

    ros_env = ensure_ros_env()
    env_config = {"road_engine": "fast", "duration": args.duration, **parse_assignments(args.env)}
    from agrl_ros.nodes.client import AgrlClient
    from msg_spec import decode_json

    print(f"collecting {args.probes} lane-change states ...", file=sys.stderr, flush=True)
    states = collect_states(env_config, min(args.probes, 400))
    probes = [states[i % len(states)] for i in range(args.probes)]
    gap = args.gap_ms * 1e-3
    # The machine's speed drifts by tens of percent over a minute, so everything compared is interleaved:
    # echo and decision probes in alternating blocks, paced and back-to-back in-process decisions, and
    # ROS and in-process closed-loop episodes one by one.
    policy = shipped_policy()
    echo_blocks, decision_blocks, paced_blocks, whole_blocks, warm_blocks = [], [], [], [], []
    with AgrlClient(name="agrl_bench") as client, NodeProcesses() as procs:
        statuses = client.collect("status")  # the decision node's counts: a fallback is not a measured decision
        procs.start("echo_node")
        procs.start("decision_node")
        for block in np.array_split(np.arange(len(probes)), args.blocks):
            chunk = [probes[i] for i in block]
            echo_blocks.append(client.roundtrip("echo", chunk, gap_s=gap))
            decision_blocks.append(client.roundtrip("decision", chunk, gap_s=gap))
            to_action, whole = inprocess_decisions(policy, chunk, gap)
            paced_blocks.append(to_action)
            whole_blocks.append(whole)
            warm_blocks.append(inprocess_decisions(policy, chunk, 0.0)[0])
        procs.stop("echo_node")
        print(
            f"closed loop: {args.episodes} ROS and {args.episodes} in-process episodes in turn ...",
            file=sys.stderr,
            flush=True,
        )
        loops = closed_loops(policy, env_config, args.episodes)
        client.spin_until(lambda: bool(statuses), 2.0)
        status = decode_json(statuses[-1]) if statuses else {}
    echo, decision = np.concatenate(echo_blocks), np.concatenate(decision_blocks)
    paced, whole, warm = (np.concatenate(b) for b in (paced_blocks, whole_blocks, warm_blocks))
    result = {
        "echo_p50_ms": _pct(echo, 50),
        "echo_p99_ms": _pct(echo, 99),
        "roundtrip_p50_ms": _pct(decision, 50),
        "roundtrip_p99_ms": _pct(decision, 99),
        "decision_inprocess_p50_ms": _pct(paced, 50),
        "decision_inprocess_p99_ms": _pct(paced, 99),
        "decision_inprocess_back_to_back_p50_ms": _pct(warm, 50),
        "decision_inprocess_whole_p50_ms": _pct(whole, 50),
        **loops,
        "probes": args.probes,
        "domain_id": int(ros_env["ROS_DOMAIN_ID"]),
        "fallbacks": int(status.get("fallbacks", 0)),
        "dropped_observations": int(status.get("dropped", 0)),
        "decision_node_status": bool(status),
    }
    overhead = result["roundtrip_p50_ms"] - result["decision_inprocess_p50_ms"]
    result["ros_overhead_p50_ms"] = overhead
    result["overhead_vs_echo"] = overhead / result["echo_p50_ms"] if result["echo_p50_ms"] else 0.0
    targets = {
        "roundtrip_p50_ms <= 2": result["roundtrip_p50_ms"] <= 2.0,
        "overhead <= 1.5 x echo p50": result["overhead_vs_echo"] <= 1.5,
        "ros_vs_inprocess >= 0.95": result["ros_vs_inprocess"] >= 0.95,
    }
    result["targets_met"] = all(targets.values())
    print(f"bare rclpy echo round trip      p50 {result['echo_p50_ms']:.3f} ms   p99 {result['echo_p99_ms']:.3f} ms")
    print(
        f"decision round trip over ROS    p50 {result['roundtrip_p50_ms']:.3f} ms   p99 "
        f"{result['roundtrip_p99_ms']:.3f} ms"
    )
    print(
        f"in-process decision, paced      p50 {result['decision_inprocess_p50_ms']:.3f} ms   p99 "
        f"{result['decision_inprocess_p99_ms']:.3f} ms   to the action (back to back p50 "
        f"{result['decision_inprocess_back_to_back_p50_ms']:.3f} ms; with the attributions, paced p50 "
        f"{result['decision_inprocess_whole_p50_ms']:.3f} ms)"
    )
    print(f"ROS overhead (p50)              {overhead:.3f} ms = {result['overhead_vs_echo']:.2f} x echo p50")
    print(
        f"closed loop: {result['ros_decisions_per_s']:.1f} decisions/s over ROS, "
        f"{result['inprocess_decisions_per_s']:.1f} in-process = {result['ros_vs_inprocess']:.3f} x "
        f"(median of {len(result['ros_vs_inprocess_pairs'])} episode pairs "
        f"{result['ros_vs_inprocess_pair_median']:.3f} x)"
    )
    for name, ok in targets.items():
        print(f"  target {name}: {'met' if ok else 'NOT met'}")
    print(
        f"decision node: {result['fallbacks']} lane-keep fallbacks, {result['dropped_observations']} dropped "
        f"observations; bridge: {result['rejected_maneuvers']} rejected maneuvers"
    )
    if args.json:
        print(json.dumps(result))
    if not status or result["fallbacks"] or result["rejected_maneuvers"]:
        print(
            "agrl bench ros: "
            + (
                "no status from the decision node: its fallbacks are unknown"
                if not status
                else "some answers were fallbacks or rejected: the figures do not measure the policy"
            ),
            file=sys.stderr,
        )
        return 1
    return 0
