"""The agrl topic contract on common_interfaces types: topics, QoS, layouts, names, encoding and validation.

The one home of the scenario names, vehicle slots, feature and action names and the safe action (plain data,
no highway-env import, so a decision node on a robot needs none); sim_bridge imports them from here.

``msg_spec.topics`` is plain data; ``msg_spec.codec`` encodes and decodes (importing std_msgs only when a
message is built). docs/ros.md documents the same contract for subscribers that are not Python.
"""

from msg_spec.codec import (
    NO_KEY,
    ArrayCodec,
    ManeuverCodec,
    ObservationCodec,
    SpecError,
    StepCodec,
    StepKey,
    Transition,
    TransitionCodec,
    check_answer,
    checkpoint_payload,
    decode_checkpoint,
    decode_header,
    decode_json,
    decode_spec,
    encode_json,
    per_action_codec,
    relevance_codec,
    spec_mismatch,
    spec_payload,
)
from msg_spec.topics import (
    ACTION_NAMES,
    DEFAULT_NAMESPACE,
    FEATURES_PER_VEHICLE,
    RAMP_SLOT,
    SAFE_ACTION,
    SCENARIOS,
    TOPICS,
    VEHICLE_SLOTS,
    QoS,
    Topic,
    action_names,
    feature_names,
    message_class,
    qos_profile,
    topic_names,
)

__all__ = [
    "ACTION_NAMES", "DEFAULT_NAMESPACE", "FEATURES_PER_VEHICLE", "NO_KEY", "RAMP_SLOT", "SAFE_ACTION", "SCENARIOS",
    "TOPICS", "VEHICLE_SLOTS", "ArrayCodec", "ManeuverCodec", "ObservationCodec", "QoS", "SpecError", "StepCodec",
    "StepKey", "Topic", "Transition", "TransitionCodec", "action_names", "check_answer", "checkpoint_payload",
    "decode_checkpoint", "decode_header", "decode_json", "decode_spec", "encode_json", "feature_names",
    "message_class", "per_action_codec", "qos_profile", "relevance_codec", "spec_mismatch", "spec_payload",
    "topic_names",
]  # fmt: skip
