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

from agrl_ros.nodes.common import LockstepWait, ParameterError, StartupError, declare, run_node
from agrl_ros.recording import BagWriter
from msg_spec import TOPICS, SpecError, decode_json, message_class, qos_profile

DEFAULT_TOPICS = ("observation", "maneuver", "step", "replay", "episode", "spec", "checkpoint", "clock")
MATCH_WAIT_S = 3.0  # at most this long at start for the publishers already in the graph to match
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
        try:
            self.writer = BagWriter(self.output, topics)
        except Exception as err:  # noqa: BLE001 - existing directory, no permission: say so and stop
            raise StartupError(f"recorder_node: cannot create {self.output}: {err}") from None
        self.done = False
        self.episode_topic = self.resolve_topic_name(TOPICS["episode"].relative)
        # A bridge waits for this recorder's subscriptions to its own topics before its first step. Those are
        # made last, once the others (the decision node's maneuver, say) have matched every publisher already
        # in the graph, so that the bridge's wait covers them too and the bag misses no step.
        others = [self._subscribe(k) for k in keys if TOPICS[k].publisher != "sim_bridge_node"]
        deadline = time.monotonic() + MATCH_WAIT_S
        while time.monotonic() < deadline and any(
            sub.get_publisher_count() < self.count_publishers(sub.topic_name) for sub in others
        ):
            time.sleep(0.01)
        if any(TOPICS[k].publisher == "decision_node" for k in keys):
            self._confirm_decision_node_sees_us()
        for key in keys:
            if TOPICS[key].publisher == "sim_bridge_node":
                self._subscribe(key)
        self.get_logger().info(f"recording {sorted(topics)} to {self.output}")

    def _confirm_decision_node_sees_us(self) -> None:
        """Wait until the decision node's side has matched our subscriptions, not only ours its publishers.

        A fresh process sees the graph fill up over a second or more (on a busy 2-core VM), so "match every
        publisher already in the graph" can be no wait at all, and matching is discovered on each side
        separately: the bridge then stepped while the decision node's publishers had not yet heard of this
        recorder, and a short run left the bag without a single maneuver (1 run in 4). The decision node's
        latched ``policy`` reaches a subscription only once its side has matched it, and it learns of our
        subscriptions in the order we made them (one reliable discovery stream), so one ``policy`` sample, asked
        for after the others, says they are matched on its side too. Without a decision node this waits
        MATCH_WAIT_S.
        """
        topic = TOPICS["policy"]
        name = self.resolve_topic_name(topic.relative)
        got: list[Any] = []
        probe = self.create_subscription(message_class(topic.msg_type), name, got.append, qos_profile(topic.qos))
        wait = LockstepWait(self, probe)
        deadline = time.monotonic() + MATCH_WAIT_S
        while not got and time.monotonic() < deadline:
            wait.spin_once(deadline - time.monotonic())
        wait.destroy()
        self.destroy_subscription(probe)

        if not got:  # none running yet (a recorder started first), or discovery is slow: say so
            self.get_logger().warning(
                f"no decision node has matched this recorder within {MATCH_WAIT_S} s: if one "
                "is running, its first messages may be missing"
            )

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


def main(args: list[str] | None = None) -> int:
    return run_node(RecorderNode, args, body=lambda node, executor: node.run(executor))


if __name__ == "__main__":
    raise SystemExit(main())
