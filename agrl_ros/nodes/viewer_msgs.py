"""The decision node's viewer streams as ROS messages: ``attribution/image`` (sensor_msgs/Image, rgb8) and
``scene/markers`` (visualization_msgs/MarkerArray), built from ``agrl_ros.viewers``' plain descriptions.

Both are best effort, keep last 2 (``msg_spec.topics.VIEWER``): a viewer that falls behind skips frames, the
lock step never waits for one. Markers are in the frame ``<namespace>/ego`` ("agrl/ego" in /agrl, "ego" in
/; no leading slash, which tf2 refuses in frame ids), so no TF is needed: make it the fixed frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from agrl_ros.nodes.viewer_cdr import image_cdr, marker_array_cdr
from agrl_ros.viewers import TEXT_HEIGHT, Box, Label, relevance_image, scene
from msg_spec import TOPICS, StepKey, message_class, qos_profile
from msg_spec.observation import OBSERVATION


def frame_id(namespace: str) -> str:
    """The ego frame of a node in ``namespace``: "/car1" → "car1/ego", "/" → "ego"."""
    ns = namespace.strip("/")
    return f"{ns}/ego" if ns else "ego"


def image_message(pixels: np.ndarray, header: Header) -> Image:
    """``[H, W, 3]`` uint8 RGB → an rgb8 Image."""
    height, width, _ = pixels.shape
    return Image(
        header=header,
        height=height,
        width=width,
        encoding="rgb8",
        is_bigendian=0,
        step=3 * width,
        data=np.ascontiguousarray(pixels, dtype=np.uint8).tobytes(),
    )


def _marker(
    header: Header,
    ns: str,
    kind: int,
    xyz: Sequence[float],
    size: Sequence[float],
    rgba: Sequence[float],
    text: str = "",
) -> Marker:
    marker = Marker(header=header, ns=ns, id=0, type=kind, action=Marker.ADD, text=text)
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = (float(v) for v in xyz)
    marker.pose.orientation.w = 1.0
    marker.scale.x, marker.scale.y, marker.scale.z = (float(v) for v in size)
    marker.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
    return marker


def marker_array(boxes: Sequence[Box], labels: Sequence[Label], header: Header) -> MarkerArray:
    """DELETEALL first (a vehicle that left the observation vanishes), then one CUBE per box and one
    TEXT_VIEW_FACING per label; each has its own ``ns`` (the slot or label name) and id 0."""
    markers = [Marker(header=header, action=Marker.DELETEALL)]
    markers += [_marker(header, b.name, Marker.CUBE, (b.x, b.y, b.z), b.size, b.rgba) for b in boxes]
    markers += [
        _marker(header, lb.name, Marker.TEXT_VIEW_FACING, (lb.x, lb.y, lb.z), (0.0, 0.0, TEXT_HEIGHT), lb.rgba, lb.text)
        for lb in labels
    ]
    return MarkerArray(markers=markers)


def _publisher(node: Node, key: str) -> Any:
    topic = TOPICS[key]  # a relative name: resolved in the node's namespace like every agrl topic
    return node.create_publisher(message_class(topic.msg_type), topic.relative, qos_profile(topic.qos))


class ViewerPublisher:
    """Publishes one decision's image and markers (after the maneuver and the attribution arrays) as CDR bytes
    written by ``viewer_cdr``: the same messages as ``image_message`` and ``marker_array`` build, for a
    fraction of rclpy's cost (docs/ros.md gives the figures)."""

    def __init__(self, node: Node, rule: str = "lrp") -> None:
        self.frame, self.rule = frame_id(node.get_namespace()), rule
        self.ranges: Mapping[str, float] = OBSERVATION  # the bridge's, once its spec says (the decision node sets it)
        self.pub_image = _publisher(node, "image")
        self.pub_markers = _publisher(node, "markers")

    def publish(
        self,
        key: StepKey,
        state: np.ndarray,
        decision: Any,
        action_names: Sequence[str],
        veto: tuple[str, int] | None = None,
    ) -> bool:
        """``decision``: an ``exploration.Decision`` with its relevance; stamped with the observation's time.
        ``veto``: (rule, maneuver sent) when the supervisor vetoed the decision (``viewers.scene``).

        A stream nobody subscribes to (no viewer, no recorder) is not rendered: asking costs ~1 µs, rendering
        and publishing both ~0.3 ms. True if anything was published.
        """
        stamp = (int(key.sec), int(key.nanosec))
        image, markers = self.pub_image.get_subscription_count() > 0, self.pub_markers.get_subscription_count() > 0
        if image:
            pixels = relevance_image(decision.relevance, decision.action)
            self.pub_image.publish(image_cdr(pixels, stamp, self.frame))
        if markers:
            boxes, labels = scene(
                state,
                decision.relevance,
                decision.q,
                decision.action,
                action_names,
                decision.explored,
                ranges=self.ranges,
                rule=self.rule,
                veto=veto,
            )
            self.pub_markers.publish(marker_array_cdr(boxes, labels, stamp, self.frame))
        return image or markers
