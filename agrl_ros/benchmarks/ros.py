"""ROS 2 overhead: decision round trip across processes beside a bare rclpy echo, closed loop vs in-process.

Measured in one run, on the same machine state:
1. bare echo: a 40-value Float64MultiArray to ``echo_node`` and back (what ROS itself costs);
2. decision round trip: observation published → maneuver received from ``decision_node`` (decode,
   validation, PAE-KAN, LRP for every action at s and s̃, D_a, encode), one message in flight;
3. in-process decision time: the same ``AttributionGuidedPolicy.decide`` on the same states, no ROS;
4. closed loop: decisions/s of sim_bridge_node + decision_node over ROS against the in-process loop
   (env.step + decide) on the same scenario, config and seeds.
Observations are real states of the scenario (collected first). Targets: round trip p50 <= 2 ms; ROS
overhead (round trip p50 - in-process p50) <= 1.5 x echo p50; closed loop over ROS >= 0.9 x in-process.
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
    parser.add_argument("--episodes", type=int, default=2, help="closed-loop episodes per round (ROS and in-process)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating in-process / ROS closed-loop rounds")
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


def inprocess_decisions(states: list[np.ndarray]) -> np.ndarray:
    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.exploration import AttributionGuidedPolicy
    from agrl_ros.nodes.common import limit_torch_threads

    limit_torch_threads()  # as the decision node does
    ck = load_checkpoint(shipped_policy_path())
    policy = AttributionGuidedPolicy(ck.model, ck.feature_names, "euclidean", 0)
    for s in states[:50]:
        policy.decide(s, 0.0)
    times = []
    for s in states:
        t = time.perf_counter()
        policy.decide(s, 0.0)
        times.append(time.perf_counter() - t)
    return np.asarray(times)


def inprocess_loop(env_config: dict[str, Any], episodes: int) -> float:
    """Decisions/s of env.step + decide, the bridge's loop without ROS. Like the ROS loop below, episode 0
    (seed 0) is a warm-up and episodes 1..N (seeds 1..N) are timed."""
    import sim_bridge
    from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
    from agrl_ros.exploration import AttributionGuidedPolicy

    ck = load_checkpoint(shipped_policy_path())
    policy = AttributionGuidedPolicy(ck.model, ck.feature_names, "euclidean", 0)
    env = sim_bridge.make("lane-change", **env_config)
    steps, wall = 0, 0.0
    for episode in range(episodes + 1):
        obs, _ = env.reset(seed=episode)
        started, done, n = time.perf_counter(), False, 0
        while not done:
            action = policy.decide(obs, 0.0).action
            obs, _, terminated, truncated, _ = env.step(action)
            done, n = terminated or truncated, n + 1
        if episode > 0:
            wall += time.perf_counter() - started
            steps += n
    env.close()
    return steps / wall


def main(args: argparse.Namespace) -> int:
    from agrl_ros.commands.train import parse_assignments
    from agrl_ros.nodes.processes import NodeProcesses, ensure_ros_env

    ros_env = ensure_ros_env()
    env_config = {"road_engine": "fast", "duration": args.duration, **parse_assignments(args.env)}
    from agrl_ros.nodes.client import AgrlClient

    print(f"collecting {args.probes} lane-change states ...", file=sys.stderr, flush=True)
    states = collect_states(env_config, min(args.probes, 400))
    probes = [states[i % len(states)] for i in range(args.probes)]
    gap = args.gap_ms * 1e-3
    # The machine's speed drifts by tens of percent over a minute, so everything compared is interleaved:
    # echo and decision probes in alternating blocks, and in-process and ROS closed loops in alternating
    # rounds (the ratio is the median over rounds), never one long run of each. Both loops are compared in steady
    # state: the first episode of every run is a warm-up and not timed.
    echo_blocks, decision_blocks, ratios, ros_rates, inproc_rates = [], [], [], [], []
    with AgrlClient(name="agrl_bench") as client, NodeProcesses() as procs:
        procs.start("echo_node")
        procs.start("decision_node")
        for block in np.array_split(np.arange(len(probes)), args.blocks):
            chunk = [probes[i] for i in block]
            echo_blocks.append(client.roundtrip("echo", chunk, gap_s=gap))
            decision_blocks.append(client.roundtrip("decision", chunk, gap_s=gap))
        procs.stop("echo_node")
        for round_ in range(args.rounds):
            inproc_rates.append(inprocess_loop(env_config, args.episodes))
            client.events.clear()
            bridge = procs.start(  # episode 0 warms up the bridge and the decision node, as in-process
                "sim_bridge_node",
                {"episodes": args.episodes + 1, "scenario_config": json.dumps(env_config),
                 "wait_for_subscribers": ["episode"]},
                label=f"sim_bridge_node_{round_}",
            )  # fmt: skip
            ends = [e for e in client.wait_done(600.0, alive=lambda b=bridge: b.poll() is None) if e["episode"] > 0]
            procs.stop(f"sim_bridge_node_{round_}")
            if not ends:
                break
            ros_rates.append(sum(int(e["steps"]) for e in ends) / sum(float(e["wall_s"]) for e in ends))
            ratios.append(ros_rates[-1] / inproc_rates[-1])
    echo, decision = np.concatenate(echo_blocks), np.concatenate(decision_blocks)
    ros_rate = float(np.median(ros_rates)) if ros_rates else 0.0
    inproc_rate = float(np.median(inproc_rates))
    ros_steps = args.episodes * args.duration * len(ros_rates)
    inproc = inprocess_decisions(probes)
    result = {
        "echo_p50_ms": _pct(echo, 50), "echo_p99_ms": _pct(echo, 99),
        "roundtrip_p50_ms": _pct(decision, 50), "roundtrip_p99_ms": _pct(decision, 99),
        "decision_inprocess_p50_ms": _pct(inproc, 50), "decision_inprocess_p99_ms": _pct(inproc, 99),
        "ros_decisions_per_s": ros_rate, "inprocess_decisions_per_s": inproc_rate,
        "ros_vs_inprocess": float(np.median(ratios)) if ratios else 0.0, "ros_vs_inprocess_rounds": ratios,
        "closed_loop_steps": ros_steps, "probes": args.probes, "domain_id": int(ros_env["ROS_DOMAIN_ID"]),
    }  # fmt: skip
    overhead = result["roundtrip_p50_ms"] - result["decision_inprocess_p50_ms"]
    result["ros_overhead_p50_ms"] = overhead
    result["overhead_vs_echo"] = overhead / result["echo_p50_ms"] if result["echo_p50_ms"] else 0.0
    targets = {
        "roundtrip_p50_ms <= 2": result["roundtrip_p50_ms"] <= 2.0,
        "overhead <= 1.5 x echo p50": result["overhead_vs_echo"] <= 1.5,
        "ros_vs_inprocess >= 0.9": result["ros_vs_inprocess"] >= 0.9,
    }
    result["targets_met"] = all(targets.values())
    print(f"bare rclpy echo round trip      p50 {result['echo_p50_ms']:.3f} ms   p99 {result['echo_p99_ms']:.3f} ms")
    print(f"decision round trip over ROS    p50 {result['roundtrip_p50_ms']:.3f} ms   p99 "
          f"{result['roundtrip_p99_ms']:.3f} ms")  # fmt: skip
    print(f"in-process decision             p50 {result['decision_inprocess_p50_ms']:.3f} ms   p99 "
          f"{result['decision_inprocess_p99_ms']:.3f} ms")  # fmt: skip
    print(f"ROS overhead (p50)              {overhead:.3f} ms = {result['overhead_vs_echo']:.2f} x echo p50")
    print(f"closed loop: {ros_rate:.1f} decisions/s over ROS, {inproc_rate:.1f} in-process (medians); "
          f"median ratio over {len(ratios)} rounds {result['ros_vs_inprocess']:.2f} x")  # fmt: skip
    for name, ok in targets.items():
        print(f"  target {name}: {'met' if ok else 'NOT met'}")
    if args.json:
        print(json.dumps(result))
    return 0 if ends else 1
