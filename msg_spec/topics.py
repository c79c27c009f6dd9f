"""Which topics exist, their common_interfaces types, layouts, QoS, and the feature and action names.

Everything here is plain data (no rclpy import), so the table in docs/ros.md, the nodes, the recorder and
the tests all read the same definitions. ``qos_profile`` turns a :class:`QoS` into an rclpy profile lazily.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

DEFAULT_NAMESPACE = "/agrl"
SPEC_VERSION = 1

# Vehicle slots and per-vehicle features (docs/CONVENTIONS.md); the yielding scenario appends "ramp".
FEATURES_PER_VEHICLE = ("presence", "x", "y", "vx", "vy", "ax")
VEHICLE_SLOTS = ("ego", "leader", "left_leader", "left_follower", "right_leader", "right_follower")
RAMP_SLOT = "ramp"
ACTION_NAMES = ("lane_left", "lane_keep", "lane_right", "accelerate", "decelerate")
SAFE_ACTION = 1  # lane_keep: what every node answers when it cannot trust its input
SCENARIOS = ("lane-change", "yielding", "merging")
STATUS_PERIOD_S = 0.25  # a latched status is republished at most this often, and within this long of a change

# Every array message starts with this header, held in the MultiArray's leading padding
# (``layout.data_offset`` = 4): the step the message belongs to and the sim-time stamp of that step.
HEADER_FIELDS = ("episode", "step", "stamp_sec", "stamp_nanosec")
HEADER_SIZE = len(HEADER_FIELDS)

# Per-step result published by the bridge on `step` after applying a maneuver.
STEP_FIELDS = (
    "reward",
    "speed",
    "comfort_cost",
    "safety_cost",
    "merge_cost",
    "collision",
    "lane_change",
    "terminated",
    "truncated",
    "action",
)


def feature_names(scenario: str) -> tuple[str, ...]:
    """``"<slot>.<feature>"`` names of a scenario's observation (36, or 42 for yielding)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {SCENARIOS}")
    slots = VEHICLE_SLOTS + ((RAMP_SLOT,) if scenario == "yielding" else ())
    return tuple(f"{slot}.{feature}" for slot in slots for feature in FEATURES_PER_VEHICLE)


def action_names(scenario: str) -> tuple[str, ...]:
    """Lane change has three actions; yielding and merging all five."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {SCENARIOS}")
    return ACTION_NAMES[:3] if scenario == "lane-change" else ACTION_NAMES


def transition_fields(n_features: int) -> tuple[str, ...]:
    """Columns of a replay transition: s (F), action, reward, s' (F), terminated, truncated."""
    return (
        tuple(f"obs[{i}]" for i in range(n_features))
        + ("action", "reward")
        + tuple(f"next_obs[{i}]" for i in range(n_features))
        + ("terminated", "truncated")
    )


@dataclass(frozen=True)
class QoS:
    """A QoS as plain data. Lock-step topics are reliable: a dropped observation would stall the loop."""

    reliable: bool = True
    transient_local: bool = False  # late joiners get the last sample (spec, checkpoint, active policy)
    depth: int = 10
    keep_all: bool = False  # history keeps every sample until taken (reliable: the writer waits, never drops)


LOCKSTEP = QoS(reliable=True, depth=10)
# The trainer may fall behind while it learns: keep every transition (depth is unused with keep_all); once DDS
# holds all it can, the bridge waits for the learner (backpressure, `agrl_ros.nodes.common.publish_waiting`),
# never drops.
REPLAY = QoS(reliable=True, depth=1000, keep_all=True)
LATCHED = QoS(reliable=True, transient_local=True, depth=1)
# Viewer streams (image, markers): a frame lost or a slow viewer must never hold up the lock step, and
# only the newest frame matters, so best effort, keep last 2.
VIEWER = QoS(reliable=False, depth=2)


@dataclass(frozen=True)
class Topic:
    key: str  # short name used in code (`topics.OBSERVATION.key`)
    relative: str  # what nodes create: a relative name, resolved by rcl in the node's namespace (`__ns:=/car1`)
    msg_type: str  # ROS type, "pkg/msg/Name"
    qos: QoS
    publisher: str
    layout: str  # for docs/ros.md: what is in the message

    def name(self, namespace: str = DEFAULT_NAMESPACE) -> str:
        """The name this topic has for a node in ``namespace``: what rcl resolves ``relative`` to. A relative
        ``namespace`` ("car1") gives a relative name, which the creating node resolves in its own namespace."""
        if self.relative.startswith("/"):
            return self.relative
        if namespace in ("", "/"):
            return f"/{self.relative}"
        return f"{namespace.rstrip('/')}/{self.relative}"


HDR = "data[0:4] = episode, step, stamp sec, nanosec (layout.data_offset = 4)"
OBSERVATION = Topic(
    "observation",
    "observation",
    "std_msgs/msg/Float64MultiArray",
    LOCKSTEP,
    "sim_bridge_node",
    f"{HDR}; dim [feature: F] (F = 36, yielding 42), values in [-1, 1], order of `feature_names`",
)
MANEUVER = Topic(
    "maneuver",
    "maneuver",
    "std_msgs/msg/Int64MultiArray",
    LOCKSTEP,
    "decision_node",
    f"{HDR} copied from the observation it answers; dim [field: 2] = action index, explored (0/1)",
)
RELEVANCE = Topic(
    "relevance",
    "attribution/relevance",
    "std_msgs/msg/Float64MultiArray",
    LOCKSTEP,
    "decision_node",
    f"{HDR}; dims [action: A, feature: F], row-major: relevance r_a(s) of each feature for Q_a, by the rule the "
    "latched policy names (attribution: lrp, eq. 12-13, or lrp-ref, against the empty road)",
)
SENSITIVITY = Topic(
    "sensitivity",
    "attribution/sensitivity",
    "std_msgs/msg/Float64MultiArray",
    LOCKSTEP,
    "decision_node",
    f"{HDR}; dim [action: A]: D_a, the attribution change under perturbation (eq. 21 or the chosen metric)",
)
RESIDUAL = Topic(
    "residual",
    "attribution/residual",
    "std_msgs/msg/Float64MultiArray",
    LOCKSTEP,
    "decision_node",
    f"{HDR}; dim [action: A]: Q_a - sum_f relevance[a, f], what the eps stabiliser absorbed, so relevance + "
    "residual = q_values to float rounding (under lrp-ref: Q_a(x0), see policy's reference_q)",
)
Q_VALUES = Topic(
    "q_values",
    "q_values",
    "std_msgs/msg/Float64MultiArray",
    LOCKSTEP,
    "decision_node",
    f"{HDR}; dim [action: A]: Q-values of the PAE-KAN",
)
STEP = Topic(
    "step",
    "step",
    "std_msgs/msg/Float64MultiArray",
    LOCKSTEP,
    "sim_bridge_node",
    f"{HDR} of the step acted on; dim [field: 10] = " + ", ".join(STEP_FIELDS),
)
REPLAY_TOPIC = Topic(
    "replay",
    "replay",
    "std_msgs/msg/Float64MultiArray",
    REPLAY,
    "sim_bridge_node",
    f"{HDR} of s; dim [field: 2F+4] = s (F), action, reward, s' (F), terminated, truncated; with a fleet key, "
    "each row's HMAC-SHA256 of its float64 data travels in the episode's end event",
)
EPISODE = Topic(
    "episode",
    "episode",
    "std_msgs/msg/String",
    LOCKSTEP,
    "sim_bridge_node",
    'JSON: {"event": "start"|"end"|"done", "episode", "scenario", ...}; "end" adds the paper\'s metrics '
    "(return, success, collision, avg_speed, safety_cost, comfort_cost, merge_cost, steps) and decision "
    'latency and timeouts; with a fleet key every event carries "hmac" and "end" carries "replay_hmac" '
    "(one HMAC per step, in step order)",
)
SPEC = Topic(
    "spec",
    "spec",
    "std_msgs/msg/String",
    LATCHED,
    "sim_bridge_node",
    'JSON: {"version", "scenario", "feature_names", "action_names", "header_fields", "step_fields", '
    '"observation", "lanes_count"}: the last two (the env\'s observation ranges, msg_spec.observation\'s keys, and '
    "its lane count) are optional; without them a reader takes msg_spec's defaults for the scenario",
)
CHECKPOINT = Topic(
    "checkpoint",
    "checkpoint",
    "std_msgs/msg/String",
    LATCHED,
    "trainer_node",
    'JSON: {"path", "step", "scenario", "method", "sha256", "hmac"}: a checkpoint file written completely (atomic '
    "rename); sha256 of its bytes, verified before it is installed; hmac only with a fleet key",
)
POLICY = Topic(
    "policy",
    "policy",
    "std_msgs/msg/String",
    LATCHED,
    "decision_node",
    'JSON: {"path", "scenario", "method", "n_features", "n_actions", "reloads", "attribution", "reference", '
    '"reference_q", "supervisor"}: the checkpoint now in use, the relevance rule (reference x0 and Q(x0) under '
    "lrp-ref) and the supervisor's mode (only under enforce can a maneuver differ from the policy's choice)",
)
STATUS = Topic(
    "status",
    "decision/status",
    "std_msgs/msg/String",
    LATCHED,
    "decision_node",
    'JSON: {"observations", "decisions", "fallbacks", "dropped", "reasons", "last_fallback", '
    '"refused_checkpoints", "last_refusal", "supervisor": {"mode", "ranges", "checked", "vetoes", "replaced", '
    '"by_rule", "no_lane", "failures"}}: counts since '
    f"start, republished within {STATUS_PERIOD_S} s of a change (fallback = answered with lane keep; no_lane = "
    "lane changes into no lane, which the ego ignores, passed as lane keep: no vetoes; ranges = spec once the "
    "rules decode with the observation ranges and lane count of the bridge's spec, else default)",
)
# decision/supervisor: one JSON object per vetoed decision (monitor or enforce). The step's header as the
# maneuver's, flat under these names, so a subscriber joins it to the maneuver and the attribution arrays.
SUPERVISOR_FIELDS = (
    *HEADER_FIELDS,
    "mode",
    "proposed",
    "proposed_name",
    "sent",
    "sent_name",
    "explored",
    "rule",
    "margins",
)
SUPERVISOR = Topic(
    "supervisor",
    "decision/supervisor",
    "std_msgs/msg/String",
    LOCKSTEP,
    "decision_node",
    "JSON, one per vetoed decision: {"
    + ", ".join(f'"{f}"' for f in SUPERVISOR_FIELDS)
    + "}: the step's header (as the maneuver's), the supervisor's mode, the policy's action, the one sent "
    "(equal under monitor), the rule that fired and the margin of every rule that applies to the proposed maneuver "
    "(> 0 satisfied, <= 0 failed; a non-finite one as null); nothing for a decision that passed, or under "
    "supervisor:=off",
)
TRAINER_STATUS = Topic(
    "trainer_status",
    "trainer/status",
    "std_msgs/msg/String",
    LATCHED,
    "trainer_node",
    'JSON: {"actors": {replay topic: {"received", "lost", "rejected"}}, "transitions", "updates", "rejected", '
    f'"lost", "last_checkpoint_step"}}: republished within {STATUS_PERIOD_S} s of a change (lost: never arrived, '
    "a gap in an actor's steps; rejected: arrived, not learned from)",
)
RECORDER_STATUS = Topic(
    "recorder_status",
    "recorder/status",
    "std_msgs/msg/String",
    LATCHED,
    "recorder_node",
    'JSON: {"id", "ready", "topics"}: a recorder is ready once every topic it records is subscribed and a '
    "decision node's publishers have matched it (its latched policy arrived); a bridge steps only when every "
    "recorder in its namespace is ready",
)
CLOCK = Topic(
    "clock",
    "clock",
    "rosgraph_msgs/msg/Clock",
    LOCKSTEP,
    "sim_bridge_node",
    "simulation time of the run, monotonic across episodes (each episode starts one decision period after the "
    "last one ended; data[0] of the headers says which episode), after every reset and step; each bridge "
    "publishes its own in its namespace: point a use_sim_time node at it with `-r /clock:=clock` (or the "
    "absolute name)",
)
IMAGE = Topic(
    "image",
    "attribution/image",
    "sensor_msgs/msg/Image",
    VIEWER,
    "decision_node",
    "rgb8, stamp of the observation: relevance [action, feature] as 12 x 12 px cells, a fixed signed-log "
    "blue-white-red scale (docs/ros.md), grey gaps between vehicle slots, a black strip on the chosen row",
)
MARKERS = Topic(
    "markers",
    "scene/markers",
    "visualization_msgs/msg/MarkerArray",
    VIEWER,
    "decision_node",
    "frame <namespace>/ego: DELETEALL, a CUBE per present vehicle coloured by its summed relevance for the "
    "chosen action (same scale), the road edges, TEXT_VIEW_FACING Q per action and the maneuver",
)

TOPICS: dict[str, Topic] = {
    t.key: t
    for t in (
        OBSERVATION,
        MANEUVER,
        RELEVANCE,
        SENSITIVITY,
        RESIDUAL,
        Q_VALUES,
        STEP,
        REPLAY_TOPIC,
        EPISODE,
        SPEC,
        CHECKPOINT,
        POLICY,
        STATUS,
        SUPERVISOR,
        TRAINER_STATUS,
        RECORDER_STATUS,
        CLOCK,
        IMAGE,
        MARKERS,
    )
}


def topic_names(namespace: str = DEFAULT_NAMESPACE, keys: Sequence[str] | None = None) -> dict[str, str]:
    """Full topic names by key."""
    return {k: TOPICS[k].name(namespace) for k in (keys or TOPICS)}


def qos_profile(qos: QoS) -> Any:
    """The rclpy ``QoSProfile`` for a :class:`QoS` (rclpy imported only here, only when called)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if qos.keep_all else HistoryPolicy.KEEP_LAST,
        depth=qos.depth,
        reliability=ReliabilityPolicy.RELIABLE if qos.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if qos.transient_local else DurabilityPolicy.VOLATILE,
    )


def message_class(msg_type: str) -> type:
    """``"std_msgs/msg/String"`` → the generated Python class."""
    import importlib

    package, _, name = msg_type.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)
