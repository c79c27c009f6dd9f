"""The agrl topic contract on common_interfaces types: topics, QoS, layouts, names, encoding and validation.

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
    encode_json,
    per_action_codec,
    relevance_codec,
    spec_payload,
)
from msg_spec.topics import (
    ACTION_NAMES,
    DEFAULT_NAMESPACE,
    SAFE_ACTION,
    SCENARIOS,
    TOPICS,
    QoS,
    Topic,
    action_names,
    feature_names,
    message_class,
    qos_profile,
    topic_names,
)

__all__ = [
    "ACTION_NAMES", "DEFAULT_NAMESPACE", "NO_KEY", "SAFE_ACTION", "SCENARIOS", "TOPICS", "ArrayCodec", "ManeuverCodec",
    "ObservationCodec", "QoS", "SpecError", "StepCodec", "StepKey", "Topic", "Transition", "TransitionCodec",
    "action_names", "check_answer", "checkpoint_payload", "decode_checkpoint", "decode_header", "decode_json",
    "encode_json", "feature_names", "message_class", "per_action_codec", "qos_profile", "relevance_codec",
    "spec_payload", "topic_names",
]  # fmt: skip
