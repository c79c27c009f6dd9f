"""recorder_node: writes chosen agrl topics to a rosbag2 bag (MCAP, Jazzy typestore) as they arrive.

Subscriptions are ``raw``: the CDR bytes from DDS go into the bag untouched (what rosbag2 itself stores).
Every message is flushed before the next is taken (agrl_ros.recording.BagWriter), so a killed recorder
leaves a truncated bag that ``read_bag`` and the offline trainer still read. Run by ``agrl record``.

Readiness, with no timeout: a volatile topic drops what is published before its reader is matched, and each
side of a match discovers it on its own, so the recorder says on its latched ``recorder/status`` when it can
miss nothing: every topic subscribed and, when it records a decision node's topics, that node's latched
``policy`` received. The probe for ``policy`` is made after the other subscriptions and a node's participant
learns of them in that order (one reliable discovery stream), so the sample proves that node's publishers
have matched them all. A bridge (``RecorderWatch``) steps only once every recorder in its namespace says so.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from typing import Any

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from agrl_ros.nodes.common import ParameterError, StartupError, declare, publisher, run_node, subscription
from msg_spec import TOPICS, SpecError, decode_json, encode_json, message_class, qos_profile

RECORDER_NODE = "recorder_node"  # the node name `agrl record` runs under; bridges count it in the graph
DEFAULT_TOPICS = ("observation", "maneuver", "step", "replay", "episode", "spec", "checkpoint", "policy", "clock")
DRAIN_QUIET_S, DRAIN_MAX_S = 0.3, 2.0  # after "done": record until nothing arrived for this long (at most that)


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder_node")
        keys = declare(self, "topics", list(DEFAULT_TOPICS), "topic keys to record (msg_spec.TOPICS)")
        self.output = declare(self, "output", "", "rosbag2 directory to create (must not exist)")
        self.duration_s = declare(self, "duration_s", 0.0, "stop after this long (0 = until stopped)", minimum=0.0)
        self.until_done = declare(self, "until_done", False, "stop when the bridge announces it is done")
        unknown = [k for k in keys if k not in TOPICS]
        if unknown or not self.output:
            raise ParameterError(
                f"recorder_node: parameter topics: unknown {unknown}, known {sorted(TOPICS)}"
                if unknown
                else "recorder_node: the output parameter is required"
            )
        # the topics of this node's namespace (`agrl record --namespace`, or `-r __ns:=`), by their full names
        topics = {self.resolve_topic_name(TOPICS[k].relative): TOPICS[k].msg_type for k in keys}
        from agrl_ros.recording import BagWriter  # rosbags: only a recorder needs it, not a bridge importing this

        try:
            self.writer = BagWriter(self.output, topics)
        except Exception as err:  # noqa: BLE001 - existing directory, no permission: say so and stop
            raise StartupError(f"recorder_node: cannot create {self.output}: {err}") from None
        self.done = False
        self.episode_topic = self.resolve_topic_name(TOPICS["episode"].relative)
        self.recorded = sorted(topics)
        self.id = f"{socket.gethostname()}:{os.getpid()}:{self.output}"
        for key in keys:
            self._subscribe(key)
        self.status_pub = publisher(self, "recorder_status")
        self.ready = not any(TOPICS[k].publisher == "decision_node" for k in keys)
        if not self.ready:  # last: see the module docstring
            self.policy_probe = subscription(self, "policy", self._on_policy)
        self._publish_status()
        self.get_logger().info(
            f"recording {self.recorded} to {self.output}"
            + ("" if self.ready else "; ready once a decision node has matched this recorder")
        )

    def _on_policy(self, _msg: Any) -> None:
        if not self.ready:
            self.ready = True
            self._publish_status()
            self.get_logger().info("a decision node has matched this recorder: ready")

    def _publish_status(self) -> None:
        self.status_pub.publish(encode_json({"id": self.id, "ready": self.ready, "topics": self.recorded}))

    def _subscribe(self, key: str) -> Any:
        topic = TOPICS[key]
        name = self.resolve_topic_name(topic.relative)
        return self.create_subscription(
            message_class(topic.msg_type), name, self._writer_for(name), qos_profile(topic.qos), raw=True
        )

    def _writer_for(self, name: str) -> Any:
        def write(data: bytes) -> None:
            self.writer.write(name, time.time_ns(), data)
            if self.until_done and name == self.episode_topic:
                from rclpy.serialization import deserialize_message
                from std_msgs.msg import String

                with contextlib.suppress(SpecError):
                    self.done = decode_json(deserialize_message(data, String)).get("event") == "done"

        return write

    def run(self, executor: SingleThreadedExecutor) -> int:
        deadline = time.monotonic() + self.duration_s if self.duration_s > 0 else float("inf")
        while not self.done and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if self.done:  # the last maneuvers and steps travel other paths than "done": take what is in flight
            quiet_since, count, stop = time.monotonic(), self.writer.count, time.monotonic() + DRAIN_MAX_S
            while time.monotonic() - quiet_since < DRAIN_QUIET_S and time.monotonic() < stop:
                executor.spin_once(timeout_sec=0.02)
                if self.writer.count != count:
                    quiet_since, count = time.monotonic(), self.writer.count
        return 0

    def close(self) -> None:
        self.writer.close()
        self.get_logger().info(f"wrote {self.writer.count} messages to {self.output}")


class RecorderWatch:
    """A bridge's view of the recorders in its namespace: ``ready`` when every one of them has said so on
    ``recorder/status`` and every reader the graph knows of the bridge's topics is matched."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.ready_ids: set[str] = set()
        self.sub = subscription(node, "recorder_status", self._on_status)

    def _on_status(self, msg: Any) -> None:
        try:
            status = decode_json(msg, ("id", "ready"))
        except SpecError:
            return
        (self.ready_ids.add if status["ready"] is True else self.ready_ids.discard)(str(status["id"]))

    def running(self) -> int:
        """Recorders in the bridge's namespace, by the graph."""
        ns = self.node.get_namespace()
        return sum(
            1
            for name, namespace in self.node.get_node_names_and_namespaces()
            if (name, namespace) == (RECORDER_NODE, ns)
        )

    def ready(self, publishers: Any, required: bool) -> bool:
        """True when no recorder runs (and none is ``required``), or when every one is ready and matched."""
        running = self.running()
        if running == 0:
            return not required
        if len(self.ready_ids) < running:
            return False
        return all(pub.get_subscription_count() >= self.node.count_subscribers(pub.topic_name) for pub in publishers)


def main(args: list[str] | None = None) -> int:
    return run_node(RecorderNode, args, body=lambda node, executor: node.run(executor))


if __name__ == "__main__":
    raise SystemExit(main())
