"""recorder_node: writes chosen agrl topics to a rosbag2 bag (MCAP, Jazzy typestore) as they arrive.

Subscriptions are ``raw``: the CDR bytes from DDS go into the bag untouched (what rosbag2 itself stores).
Every message is flushed before the next is taken (agrl_ros.recording.BagWriter), so a killed recorder
leaves a truncated bag that ``read_bag`` and the offline trainer still read. Run by ``agrl record``.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from agrl_ros.nodes.common import ParameterError, StartupError, declare, run_node
from agrl_ros.recording import BagWriter
from msg_spec import DEFAULT_NAMESPACE, TOPICS, SpecError, decode_json, message_class, qos_profile

DEFAULT_TOPICS = ("observation", "maneuver", "step", "replay", "episode", "spec", "checkpoint", "clock")
MATCH_WAIT_S = 3.0  # at most this long at start for the publishers already in the graph to match
DRAIN_QUIET_S, DRAIN_MAX_S = 0.3, 2.0  # after "done": record until nothing arrived for this long (at most that)


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder_node")
        self.namespace = declare(self, "namespace", DEFAULT_NAMESPACE, "prefix of every agrl topic")
        keys = declare(self, "topics", list(DEFAULT_TOPICS), "topic keys to record (msg_spec.TOPICS)")
        self.output = declare(self, "output", "", "rosbag2 directory to create (must not exist)")
        self.duration_s = declare(self, "duration_s", 0.0, "stop after this long (0 = until stopped)", minimum=0.0)
        self.until_done = declare(self, "until_done", False, "stop when the bridge announces it is done")
        unknown = [k for k in keys if k not in TOPICS]
        if unknown or not self.output:
            raise ParameterError(f"recorder_node: parameter topics: unknown {unknown}, known {sorted(TOPICS)}"
                                 if unknown else "recorder_node: the output parameter is required")  # fmt: skip
        topics = {TOPICS[k].name(self.namespace): TOPICS[k].msg_type for k in keys}
        try:
            self.writer = BagWriter(self.output, topics)
        except Exception as err:  # noqa: BLE001 - existing directory, no permission: say so and stop
            raise StartupError(f"recorder_node: cannot create {self.output}: {err}") from None
        self.done = False
        self.episode_topic = TOPICS["episode"].name(self.namespace)
        # A bridge waits for this recorder's subscriptions to its own topics before its first step. Those are
        # made last, once the others (the decision node's maneuver, say) have matched every publisher already
        # in the graph, so that the bridge's wait covers them too and the bag misses no step.
        others = [self._subscribe(k) for k in keys if TOPICS[k].publisher != "sim_bridge_node"]
        deadline = time.monotonic() + MATCH_WAIT_S
        while time.monotonic() < deadline and any(
                sub.get_publisher_count() < self.count_publishers(sub.topic_name) for sub in others):  # fmt: skip
            time.sleep(0.01)
        for key in keys:
            if TOPICS[key].publisher == "sim_bridge_node":
                self._subscribe(key)
        self.get_logger().info(f"recording {sorted(topics)} to {self.output}")

    def _subscribe(self, key: str) -> Any:
        topic = TOPICS[key]
        name = topic.name(self.namespace)
        return self.create_subscription(message_class(topic.msg_type), name, self._writer_for(name),
                                        qos_profile(topic.qos), raw=True)  # fmt: skip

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


def main(args: list[str] | None = None) -> int:
    return run_node(RecorderNode, args, body=lambda node, executor: node.run(executor))


if __name__ == "__main__":
    raise SystemExit(main())
