"""What the viewer streams (attribution/image, scene/markers) add to each decision of the decision node.

The real ``DecisionNode`` is built in this process (namespace ``/agrl_bench_viewers``) and its per-observation
handler is timed on real lane-change observations, call by call in turn with the viewer streams on and
off (``publish_viewers``), while an ``agrl record`` of both streams runs in another process (a subscriber,
as a viewer would be). Paced (``--gap-ms`` between calls, as in the lock step, where the node idles through
each env.step) and back to back; and on and off with nobody subscribed (streams nobody watches are not
rendered). All of it happens after the maneuver is published, so none of it is decision latency.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from typing import Any

import numpy as np

NS = "/agrl_bench_viewers"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    parser.add_argument("--states", type=int, default=400, help="observations, each handled once per kind and pass")
    parser.add_argument("--passes", type=int, default=3, help="passes over the observations")
    parser.add_argument("--gap-ms", type=float, default=5.0, help="pause between paced calls")


def _time(node: Any, viewers: Any, msgs: list[Any], passes: int, gap_s: float) -> dict[str, np.ndarray]:
    """Seconds per ``_decide`` call with the viewers on and off, alternating call by call."""
    for msg in msgs[:50]:
        node._decide(msg)  # warm-up: kernels, codecs, first publishes
    times: dict[str, list[float]] = {"on": [], "off": []}
    for rep in range(passes):
        for i, msg in enumerate(msgs):
            kind = "on" if (i + rep) % 2 == 0 else "off"
            node.viewers = viewers if kind == "on" else None
            if gap_s > 0:
                time.sleep(gap_s)
            start = time.perf_counter()
            node._decide(msg)
            times[kind].append(time.perf_counter() - start)
    node.viewers = viewers
    return {k: np.asarray(v) for k, v in times.items()}


def main(args: argparse.Namespace) -> int:
    import rclpy

    from agrl_ros.benchmarks.ros import collect_states
    from agrl_ros.nodes.processes import NodeProcesses, ensure_ros_env
    from msg_spec import ObservationCodec, StepKey

    ensure_ros_env()
    states = collect_states({"road_engine": "fast"}, args.states)
    codec = ObservationCodec(len(states[0]))
    msgs = [codec.encode(StepKey(0, i, i, 0), s, fresh=True) for i, s in enumerate(states)]
    gap = args.gap_ms * 1e-3
    rclpy.init(args=["agrl_bench_viewers", "--ros-args", "-r", f"__ns:={NS}"])
    from agrl_ros.nodes.decision_node import DecisionNode

    result: dict[str, Any] = {"states": len(msgs), "passes": args.passes, "gap_ms": args.gap_ms}
    try:
        node = DecisionNode()
        viewers = node.viewers
        unwatched = _time(node, viewers, msgs, args.passes, gap)
        with NodeProcesses() as procs:
            procs.start(
                "recorder_node",
                {"output": tempfile.mkdtemp(prefix="agrl-bench-viewers-") + "/bag", "topics": ["image", "markers"]},
                namespace=NS,
            )
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and not (
                viewers.pub_image.get_subscription_count() and viewers.pub_markers.get_subscription_count()
            ):
                time.sleep(0.05)
            result["watched"] = bool(viewers.pub_image.get_subscription_count())
            paced, warm = _time(node, viewers, msgs, args.passes, gap), _time(node, viewers, msgs, args.passes, 0.0)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    for name, t in (("paced", paced), ("back_to_back", warm), ("unwatched_paced", unwatched)):
        on, off = (float(np.median(t[k]) * 1e3) for k in ("on", "off"))
        result[name] = {
            "on_p50_ms": on,
            "off_p50_ms": off,
            "added_p50_ms": on - off,
            "on_p99_ms": float(np.percentile(t["on"], 99) * 1e3),
            "off_p99_ms": float(np.percentile(t["off"], 99) * 1e3),
        }
        print(
            f"{name:16s} per observation p50: viewers on {on:.3f} ms, off {off:.3f} ms, added {on - off:+.3f} ms "
            f"(p99 {result[name]['on_p99_ms']:.3f} / {result[name]['off_p99_ms']:.3f} ms)"
        )
    if not result["watched"]:
        print("agrl bench viewers: the recorder never subscribed; the watched figures measure nothing")
    if args.json:
        print(json.dumps(result))
    return 0 if result["watched"] else 1
