"""echo_node: the bare rclpy baseline for ``agrl bench ros``: republishes every request unchanged.

No decoding, no validation, no policy: the round trip through it is what ROS itself costs between two
processes for a message of the observation's size, measured in the same run as the decision round trip.
It waits the way the decision node does (``spin_lockstep``), so the baseline has the same transport.
"""

from __future__ import annotations

from typing import Any

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from agrl_ros.nodes.common import run_node, spin_lockstep
from msg_spec import TOPICS, qos_profile

ECHO_REQUEST, ECHO_REPLY = "echo/request", "echo/reply"


class EchoNode(Node):
    def __init__(self) -> None:
        super().__init__("echo_node")
        qos = qos_profile(TOPICS["observation"].qos)  # the same QoS as the lock-step topics
        self.pub = self.create_publisher(Float64MultiArray, ECHO_REPLY, qos)
        self.sub_request = self.create_subscription(Float64MultiArray, ECHO_REQUEST, self.on_request, qos)

    def on_request(self, msg: Any) -> None:
        self.pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    return run_node(EchoNode, args, body=lambda node, executor: spin_lockstep(node, executor, node.sub_request))


if __name__ == "__main__":
    raise SystemExit(main())
