"""An in-process rclpy client of the agrl topics, for the demo, the benchmark and the tests.

``AgrlClient`` watches episode events, collects messages of any agrl topic, and probes round trips: it
publishes an observation (or an echo request) and spins until the answer with the same key arrives.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from agrl_ros.nodes.common import LockstepWait, publisher, subscription
from agrl_ros.nodes.echo_node import ECHO_REPLY, ECHO_REQUEST
from msg_spec import (
    DEFAULT_NAMESPACE,
    TOPICS,
    ObservationCodec,
    SpecError,
    StepKey,
    decode_header,
    decode_json,
    qos_profile,
)

DRAIN_S = 1.0  # [s] once a sender is gone, how long spin_until still takes what it had sent


class AgrlClient:
    """Owns an rclpy context (initialised if needed), one node and one SingleThreadedExecutor."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, name: str = "agrl_client") -> None:
        self.owns_context = not rclpy.ok()
        if self.owns_context:
            rclpy.init(args=[])
        self.node = Node(name, namespace=namespace)  # the agrl topics are relative: resolved in this namespace
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.events: list[dict[str, Any]] = []
        self.received: dict[str, list[Any]] = {}
        self.subscriptions: dict[str, Any] = {}
        self.on_event: Callable[[dict[str, Any]], None] | None = None
        subscription(self.node, "episode", self._on_episode)

    def _on_episode(self, msg: Any) -> None:
        try:
            event = decode_json(msg, ("event",))
        except SpecError:
            return
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def collect(self, key: str) -> list[Any]:
        """Start keeping every message of topic ``key``; returns the (growing) list."""
        store = self.received.setdefault(key, [])
        self.subscriptions[key] = subscription(self.node, key, store.append)
        return store

    def wait_for_publishers(self, keys: Sequence[str], timeout: float) -> bool:
        """Spin until every collected topic in ``keys`` is matched with a publisher: DDS discovery takes a
        moment, and a message published before the match is never delivered."""
        return self.spin_until(lambda: all(self.subscriptions[k].get_publisher_count() > 0 for k in keys), timeout)

    def spin_until(self, done: Callable[[], bool], timeout: float, alive: Callable[[], bool] | None = None) -> bool:
        """Spin until ``done()``, ``timeout`` s, or ``alive()`` turns false (the sender is gone); in that last
        case what it sent before it went may still be queued here, so that is taken first (up to DRAIN_S)."""
        deadline = time.monotonic() + timeout
        while not done():
            if time.monotonic() > deadline:
                return done()
            if alive is not None and not alive():
                drain_end = min(deadline, time.monotonic() + DRAIN_S)
                while not done() and time.monotonic() < drain_end:
                    self.executor.spin_once(timeout_sec=0.05)
                return done()
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def wait_done(self, timeout: float, alive: Callable[[], bool] | None = None) -> list[dict[str, Any]]:
        """Spin until the bridge's "done" event; the "end" events seen."""
        self.spin_until(lambda: any(e["event"] == "done" for e in self.events), timeout, alive)
        return [e for e in self.events if e["event"] == "end"]

    # ------------------------------------------------------------------------------------------------
    def roundtrip(
        self, kind: str, states: Sequence[np.ndarray], warmup: int = 50, gap_s: float = 0.002, timeout: float = 2.0
    ) -> np.ndarray:
        """Round-trip times [s] publish → answer received, one message in flight at a time.

        ``kind="decision"``: observations to a decision node, answered by maneuvers with the same key.
        ``kind="echo"``: the same-size Float64MultiArray to echo_node and back. ``gap_s`` between probes
        lets the answering node finish its after-work (the attribution arrays), as the env step does in
        the real loop; it is the same for both kinds.
        """
        n_features = len(states[0])
        codec = ObservationCodec(n_features)
        got: list[StepKey] = []
        if kind == "decision":
            pub = publisher(self.node, "observation")
            sub = subscription(self.node, "maneuver", lambda m: got.append(decode_header(m)))
        else:
            qos = qos_profile(TOPICS["observation"].qos)
            pub = self.node.create_publisher(Float64MultiArray, ECHO_REQUEST, qos)
            sub = self.node.create_subscription(
                Float64MultiArray, ECHO_REPLY, lambda m: got.append(decode_header(m)), qos
            )
        self.spin_until(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0, 30.0)
        self.spin_until(lambda: False, 0.5)  # both ends matched
        answer = LockstepWait(self.node, sub)  # waits as the bridge does
        times = []
        for i in range(warmup + len(states)):
            key = StepKey(0, i, i, 0)
            msg = codec.encode(key, states[i % len(states)])
            got.clear()
            sent = time.perf_counter()
            pub.publish(msg)
            deadline = sent + timeout
            while key not in got and time.perf_counter() < deadline:
                answer.spin_once(deadline - time.perf_counter())
            if key not in got:
                raise TimeoutError(f"no {kind} answer to probe {i} within {timeout} s")
            if i >= warmup:
                times.append(time.perf_counter() - sent)
            end = time.perf_counter() + gap_s
            while time.perf_counter() < end:
                self.executor.spin_once(timeout_sec=max(0.0, end - time.perf_counter()))
        answer.destroy()
        self.node.destroy_publisher(pub)
        self.node.destroy_subscription(sub)
        return np.asarray(times)

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown()
        if self.owns_context:
            rclpy.try_shutdown()

    def __enter__(self) -> AgrlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
