"""The topic contract: round trips, every malformation named, maneuver matching, docs in step with code."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension

import msg_spec
from msg_spec import (
    ManeuverCodec,
    ObservationCodec,
    SpecError,
    StepCodec,
    StepKey,
    TransitionCodec,
    check_answer,
    decode_header,
    relevance_codec,
)
from msg_spec.topics import HEADER_SIZE, STEP_FIELDS

KEY = StepKey.at(3, 17, 17.25)


def roundtrip(msg, cls):
    """Through CDR, as a subscriber in another process would see it."""
    return deserialize_message(serialize_message(msg), cls)


def test_step_key_is_exact_and_orders():
    assert tuple(KEY) == (3, 17, 17, 250_000_000)
    assert math.isclose(KEY.time, 17.25)
    key = StepKey.at(1, 2, 123456.000000001)
    assert decode_header(ObservationCodec(2).encode(key, [0.0, 0.0])) == key


def test_observation_roundtrip_and_layout():
    obs = np.linspace(-1, 1, 36, dtype=np.float32)
    msg = roundtrip(ObservationCodec(36).encode(KEY, obs), Float64MultiArray)
    assert msg.layout.data_offset == HEADER_SIZE
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [("feature", 36, 36)]
    key, state = ObservationCodec(36).decode(msg)
    assert key == KEY and state.dtype == np.float32
    np.testing.assert_array_equal(state, obs)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda m: setattr(m, "data", list(m.data)[:-1]), "wrong length"),
        (lambda m: m.data.__setitem__(10, float("nan")), "NaN or Inf"),
        (lambda m: m.data.__setitem__(10, float("inf")), "NaN or Inf"),
        (lambda m: m.data.__setitem__(10, 1.5), "out of range"),
        (lambda m: setattr(m.layout, "data_offset", 0), "unknown layout"),
        (lambda m: setattr(m.layout, "dim", [MultiArrayDimension(label="x", size=36, stride=36)]), "unknown layout"),
        (lambda m: m.data.__setitem__(1, 2.5), "not four integers"),
        (lambda m: m.data.__setitem__(0, -4.0), "header out of range"),
    ],
)
def test_observation_malformations_are_named(mutate, reason):
    msg = ObservationCodec(36).encode(KEY, np.zeros(36), fresh=True)
    mutate(msg)
    with pytest.raises(SpecError, match=reason):
        ObservationCodec(36).decode(msg)


def test_wrong_feature_count_is_rejected():
    msg = ObservationCodec(42).encode(KEY, np.zeros(42))
    with pytest.raises(SpecError, match="unknown layout"):
        ObservationCodec(36).decode(msg)


def test_maneuver_roundtrip_and_validation():
    codec = ManeuverCodec(3)
    msg = roundtrip(codec.encode_action(KEY, 2, True), Int64MultiArray)
    assert codec.decode(msg) == (KEY, 2, True)
    with pytest.raises(SpecError, match="out of range"):
        ManeuverCodec(3).decode(ManeuverCodec(5).encode_action(KEY, 4))


def test_answer_matching_detects_stale_and_mismatched():
    assert check_answer(KEY, KEY) is None
    assert "stale" in check_answer(KEY, StepKey(3, 16, 16, 0))
    assert "mismatched" in check_answer(KEY, StepKey(3, 17, 17, 0))  # same step, other stamp
    assert "mismatched" in check_answer(KEY, StepKey(4, 0, 0, 0))
    assert "no observation pending" in check_answer(None, KEY)


def test_attribution_layouts():
    r = np.arange(3 * 36, dtype=float).reshape(3, 36)
    msg = roundtrip(relevance_codec(3, 36).encode(KEY, r), Float64MultiArray)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [("action", 3, 108), ("feature", 36, 36)]
    key, body = relevance_codec(3, 36).decode(msg)
    np.testing.assert_array_equal(body, r)
    # A non-Python subscriber reads element [a, f] at data_offset + a * stride[1] + f.
    assert msg.data[HEADER_SIZE + 2 * 36 + 5] == r[2, 5]


def test_step_and_transition_roundtrip():
    info = {
        "speed": 25.0,
        "comfort_cost": 0.1,
        "safety_cost": 0.0,
        "merge_cost": 0.0,
        "collision": False,
        "lane_change": True,
    }
    key, row = StepCodec().decode_step(
        roundtrip(StepCodec().encode_step(KEY, 0.5, info, False, True, 2), Float64MultiArray)
    )
    assert key == KEY and set(row) == set(STEP_FIELDS)
    assert row["reward"] == 0.5 and row["lane_change"] == 1.0 and row["truncated"] == 1.0 and row["action"] == 2
    codec = TransitionCodec(36, 3)
    s, s2 = np.full(36, 0.25, np.float32), np.full(36, -0.5, np.float32)
    t = codec.decode_transition(roundtrip(codec.encode_transition(KEY, s, 1, -1.0, s2, True, False), Float64MultiArray))
    assert (t.key, t.action, t.reward, t.terminated, t.truncated) == (KEY, 1, -1.0, True, False)
    np.testing.assert_array_equal(t.obs, s)
    np.testing.assert_array_equal(t.next_obs, s2)
    bad = codec.encode_transition(KEY, s, 1, -1.0, s2, True, False)
    bad.data[HEADER_SIZE + 36] = 7.0
    with pytest.raises(SpecError, match="action"):
        codec.decode_transition(bad)
    for value in (math.inf, -math.inf, math.nan):  # the reward has no range bound, but must be finite
        bad = codec.encode_transition(KEY, s, 1, -1.0, s2, True, False)
        bad.data[HEADER_SIZE + 37] = value
        with pytest.raises(SpecError, match="NaN or Inf"):
            codec.decode_transition(bad)


def test_names_match_the_scenarios():
    sim_bridge = pytest.importorskip("sim_bridge")
    for scenario in msg_spec.SCENARIOS:
        env = sim_bridge.make(scenario)
        assert tuple(env.unwrapped.feature_names) == msg_spec.feature_names(scenario)
        assert tuple(env.unwrapped.action_names) == msg_spec.action_names(scenario)
        env.close()
    assert msg_spec.SAFE_ACTION == sim_bridge.SAFE_ACTION


def test_topic_names_follow_the_namespace():
    names = msg_spec.topic_names("/robot1/agrl")
    assert names["observation"] == "/robot1/agrl/observation"
    assert names["relevance"] == "/robot1/agrl/attribution/relevance"
    assert names["clock"] == "/robot1/agrl/clock"  # each bridge has its own clock (docs/ros.md)
    assert msg_spec.topic_names("car1")["replay"] == "car1/replay"  # relative: resolved in the node's namespace
    assert all(not t.relative.startswith("/") for t in msg_spec.TOPICS.values())  # nothing escapes `__ns`


def test_docs_table_lists_every_topic():
    text = (Path(__file__).resolve().parents[2] / "docs" / "ros.md").read_text()
    for topic in msg_spec.TOPICS.values():
        assert f"`{topic.name()}`" in text, topic.name()
        assert topic.msg_type.replace("/msg/", "/") in text or topic.msg_type in text


def _veto(**overrides):
    margins = {"ttc_leader": -0.4, "gap_left_follower": math.inf}
    payload = msg_spec.supervisor_payload(KEY, "enforce", 0, 1, False, "ttc_leader", margins, msg_spec.ACTION_NAMES)
    return {**payload, **overrides}


def test_supervisor_message_roundtrip_and_strict_json():
    from std_msgs.msg import String

    msg = roundtrip(msg_spec.encode_json(_veto()), String)
    key, payload = msg_spec.decode_supervisor(msg, 3)
    assert key == KEY  # the maneuver's header, so a subscriber joins the veto to the maneuver and the arrays
    assert (payload["proposed"], payload["proposed_name"], payload["sent"], payload["sent_name"]) == (
        0,
        "lane_left",
        1,
        "lane_keep",
    )
    assert payload["rule"] == "ttc_leader" and payload["mode"] == "enforce" and payload["explored"] is False
    # A rule with nothing to measure has an infinite margin; strict JSON has no Infinity, so it is null.
    assert payload["margins"] == {"ttc_leader": -0.4, "gap_left_follower": None}
    json.loads(msg.data, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert tuple(sorted(payload)) == tuple(sorted(msg_spec.topics.SUPERVISOR_FIELDS))


@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"step": 2.5}, "not four integers"),
        ({"episode": -1}, "not four integers"),
        ({"proposed": 3}, "proposed 3 is not an action index below 3"),
        ({"sent": True}, "sent True is not an action index"),
        ({"rule": ""}, "not a rule name"),
        ({"margins": {"ttc_leader": "low"}}, "margins"),
    ],
)
def test_supervisor_malformations_are_named(overrides, reason):
    with pytest.raises(SpecError, match=reason):
        msg_spec.decode_supervisor(msg_spec.encode_json(_veto(**overrides)), 3)


def test_supervisor_message_without_a_field_is_rejected():
    missing = {k: v for k, v in _veto().items() if k != "margins"}
    with pytest.raises(SpecError, match="lacks"):
        msg_spec.decode_supervisor(msg_spec.encode_json(missing), 3)


def test_supervisor_topic_is_the_decision_nodes():
    topic = msg_spec.TOPICS["supervisor"]
    assert topic.name() == "/agrl/decision/supervisor" and topic.msg_type == "std_msgs/msg/String"
    assert topic.publisher == "decision_node" and topic.qos == msg_spec.topics.LOCKSTEP
    assert all(f'"{field}"' in topic.layout for field in msg_spec.topics.SUPERVISOR_FIELDS)
    assert '"supervisor"' in msg_spec.TOPICS["status"].layout and '"supervisor"' in msg_spec.TOPICS["policy"].layout
