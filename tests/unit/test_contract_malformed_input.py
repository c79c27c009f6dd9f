"""Issue 12, the contract and the bag reader without processes: each defect's repro, then property-based
fuzzing (Hypothesis) that arbitrary arrays, layouts, headers and bytes raise nothing but the documented
error (``SpecError`` for msg_spec, ``RecordingError`` for recordings)."""

from __future__ import annotations

import contextlib
import logging
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, MultiArrayLayout, String

import msg_spec
from agrl_ros.checkpoint import CheckpointError, load_checkpoint, shipped_policy_path, shipped_prior_path
from agrl_ros.recording import BagMessage, BagWriter, RecordingError, read_bag
from msg_spec import (
    GapCounter,
    ManeuverCodec,
    ObservationCodec,
    SpecError,
    StepKey,
    TransitionCodec,
    decode_header,
    encode_json,
    spec_mismatch,
    spec_payload,
)

REPLAY = msg_spec.TOPICS["replay"].name()
SPEC = msg_spec.TOPICS["spec"].name()
FLOAT_TYPE = "std_msgs/msg/Float64MultiArray"


def _array(values, dims=(("feature", 36, 36),), offset=4, cls=Float64MultiArray):
    msg = cls()
    msg.layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=lb, size=sz, stride=st_) for lb, sz, st_ in dims], data_offset=offset
    )
    msg.data = list(values)
    return msg


# ---------------------------------------------------------------------------------------------------- items 1, 5, 8
@pytest.mark.parametrize(
    "head",
    [
        (1e19, 0, 0, 0),
        (0, 1e300, 0, 0),
        (0, 0, 1e19, 0),
        (2.0**63, 0, 0, 0),
        (-1, 0, 0, 0),
        (0, -3, 0, 0),
        (0, 2.5, 0, 0),
        (0, 0, 0, 1e9),
    ],
)
def test_header_out_of_range_is_a_spec_error(head):
    # 1e19 used to pass as an integer, then the int64 maneuver answering it raised OverflowError (item 1)
    with pytest.raises(SpecError, match="header"):
        ObservationCodec(36).decode(_array([*head, *np.zeros(36)]))


def test_largest_header_round_trips_into_the_int64_answer():
    key = StepKey(2**53 - 1, 2**53 - 1, 2**53 - 1, 999_999_999)
    decoded, _ = ObservationCodec(2).decode(ObservationCodec(2).encode(key, [0.0, 0.0]))
    assert decoded == key
    assert decode_header(ManeuverCodec(3).encode_action(decoded, 1)) == key


@pytest.mark.parametrize("stride", [0, 1, 37])
def test_wrong_stride_is_an_unknown_layout(stride):
    with pytest.raises(SpecError, match="strides"):
        ObservationCodec(36).decode(_array([0, 0, 0, 0, *np.zeros(36)], dims=(("feature", 36, stride),)))


def test_two_dimensional_strides_follow_the_ros_convention():
    codec = msg_spec.relevance_codec(3, 36)
    good = codec.encode(StepKey(0, 0, 0, 0), np.zeros((3, 36)))
    assert codec.decode(good)[1].shape == (3, 36)
    bad = _array([0, 0, 0, 0, *np.zeros(108)], dims=(("action", 3, 36), ("feature", 36, 36)))  # stride[0] = 36
    with pytest.raises(SpecError, match="strides"):
        codec.decode(bad)


@pytest.mark.parametrize(("terminated", "truncated"), [(2.0, 0.0), (0.0, -1.0), (0.5, 0.0), (1.0, 3.0)])
def test_transition_flags_must_be_zero_or_one(terminated, truncated):
    codec = TransitionCodec(36, 3)
    msg = codec.encode_transition(StepKey(0, 1, 0, 0), np.zeros(36), 1, 0.5, np.zeros(36), False, False)
    msg.data[-2], msg.data[-1] = terminated, truncated
    with pytest.raises(SpecError, match="not 0 or 1"):
        codec.decode_transition(msg)
    msg.data[-2], msg.data[-1] = 1.0, 0.0
    assert codec.decode_transition(msg)[5:] == (True, False)


def test_spec_mismatch_names_scenario_features_and_actions():
    lane = spec_payload("lane-change", msg_spec.feature_names("lane-change"), msg_spec.action_names("lane-change"))
    assert spec_mismatch(lane, "lane-change", lane["feature_names"], lane["action_names"]) is None
    # merging has lane change's 36 features: only the scenario and the actions tell them apart
    problem = spec_mismatch(lane, "merging", msg_spec.feature_names("merging"), msg_spec.action_names("merging"))
    assert problem == "scenario 'lane-change' vs 'merging', 3 vs 5 actions"


def test_a_spec_carries_the_envs_observation_ranges_and_lanes_and_bad_ones_are_spec_errors():
    names = msg_spec.feature_names("lane-change"), msg_spec.action_names("lane-change")
    spec = spec_payload("lane-change", *names, {"x_range": 50}, 5)
    decoded = msg_spec.decode_spec(encode_json(spec))
    assert decoded["observation"] == {"x_range": 50.0} and decoded["lanes_count"] == 5
    assert "observation" not in spec_payload("lane-change", *names)  # optional: readers take the defaults
    bad = [
        ("observation", [50], "not a JSON object of ranges"),
        ("observation", {"x_rnage": 50}, r"unknown ranges \['x_rnage'\]"),
        ("observation", {"x_range": -1}, "x_range=-1 is not a finite number > 0"),
        ("observation", {"x_range": "50"}, "x_range='50' is not a finite number > 0"),
        ("lanes_count", 0, "lanes_count=0 is not an integer >= 1"),
        ("lanes_count", True, "lanes_count=True is not an integer >= 1"),
    ]
    for key, value, message in bad:
        with pytest.raises(SpecError, match=message):
            msg_spec.decode_spec(encode_json({**spec, key: value}))


def test_gap_counter_counts_only_lost_steps():
    gaps = GapCounter()
    seen = [gaps.see(0, s) for s in (0, 1, 2, 9, 10)]  # 3..8 lost
    assert seen == [0, 0, 0, 6, 0]
    assert gaps.see(1, 2) == 2  # a new episode whose steps 0 and 1 never came
    assert gaps.see(0, 0) == 0 and gaps.see(0, 1) == 0  # a new run starts a new sequence
    assert gaps.lost == 8


# ---------------------------------------------------------------------------------------------------- one home
def test_sim_bridge_keeps_msg_spec_names():
    sim_bridge = pytest.importorskip("sim_bridge")
    assert set(sim_bridge.SCENARIOS) == set(msg_spec.SCENARIOS)
    assert tuple(sim_bridge.ACTION_NAMES) == msg_spec.ACTION_NAMES
    assert sim_bridge.SAFE_ACTION == msg_spec.SAFE_ACTION == msg_spec.ACTION_NAMES.index("lane_keep")
    assert tuple(sim_bridge.FEATURES_PER_VEHICLE) == msg_spec.FEATURES_PER_VEHICLE
    assert tuple(sim_bridge.SLOTS)[: len(msg_spec.VEHICLE_SLOTS)] == msg_spec.VEHICLE_SLOTS


# ---------------------------------------------------------------------------------------------------- shipped policy
def test_shipped_policy_follows_the_scenario():
    assert shipped_policy_path("lane-change") == shipped_policy_path()
    assert shipped_policy_path().name == "lane_change_agrl.pt"
    assert shipped_prior_path("lane-change").name == "lane_change_prior.pt"
    for scenario in msg_spec.SCENARIOS:  # every scenario ships a policy that fits it, and its prior
        checkpoint = load_checkpoint(shipped_policy_path(scenario))
        assert checkpoint.scenario == scenario and checkpoint.method == "agrl"
        assert tuple(checkpoint.feature_names) == msg_spec.feature_names(scenario)
        assert tuple(checkpoint.action_names) == msg_spec.action_names(scenario)
        assert shipped_prior_path(scenario).name == f"{scenario.replace('-', '_')}_prior.pt"
    with pytest.raises(CheckpointError, match="no shipped policy for scenario '../lane_change'.*lane-change"):
        shipped_policy_path("../lane_change")
    with pytest.raises(CheckpointError, match="no shipped prior"):
        shipped_prior_path("../lane_change")


# ---------------------------------------------------------------------------------------------------- items 2, 3, 4
def _bag(path, rows=10, extra=None):
    """A closed bag: the lane-change spec, ``rows`` good transitions, and ``extra`` (topic -> raw bytes)."""
    codec = TransitionCodec(36, 3)
    topics = {REPLAY: FLOAT_TYPE, SPEC: "std_msgs/msg/String", **{t: FLOAT_TYPE for t in extra or {}}}
    with BagWriter(path, topics) as writer:
        spec = spec_payload("lane-change", msg_spec.feature_names("lane-change"), msg_spec.action_names("lane-change"))
        writer.write(SPEC, 1, serialize_message(encode_json(spec)))
        for i in range(rows):
            msg = codec.encode_transition(StepKey(0, i, i, 0), np.zeros(36), 1, 0.1, np.zeros(36), False, False)
            writer.write(REPLAY, 10 + i, serialize_message(msg))
        for topic, data in (extra or {}).items():
            writer.write(topic, 1000, data)
    return path


def test_empty_topic_filter_reads_nothing(tmp_path):
    bag = _bag(tmp_path / "b", rows=3, extra={"/robot2/agrl/replay": b"\x00\x01\x00\x00"})
    assert list(read_bag(bag, ["/agrl/nothing"])) == []  # rosbags returns every topic for no connections
    assert list(read_bag(bag, [])) == []
    assert len(list(read_bag(bag, [REPLAY]))) == 3


def test_cut_mcap_with_metadata_reads_its_prefix(tmp_path, caplog):
    bag = _bag(tmp_path / "b", rows=100)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(0.6 * len(data))])  # metadata.yaml stays: rosbags' Reader says "end magic"
    with caplog.at_level(logging.WARNING):
        rows = [TransitionCodec(36, 3).decode_transition(m.decode()).key.step for m in read_bag(bag, [REPLAY])]
    assert 40 <= len(rows) < 100 and rows == list(range(len(rows)))
    assert "cut short" in caplog.text and "unreadable by rosbags" in caplog.text


def test_undecodable_cdr_is_a_recording_error():
    with pytest.raises(RecordingError, match="undecodable"):
        BagMessage(REPLAY, FLOAT_TYPE, 0, b"\x00\x01\x00\x00\xff").decode()
    with pytest.raises(RecordingError, match="undecodable"):
        BagMessage(REPLAY, "no_such/msg/Type", 0, b"").decode()


# ---------------------------------------------------------------------------------------------------- fuzz: msg_spec
HEADER_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**64), 2**64).map(float),
    st.sampled_from([0.0, 1.0, 2.0**53 - 1, 2.0**53, 2.0**63, 1e9 - 1, 1e9, -0.0]),
)
BODY_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1.0, 1.0))
LABELS = st.sampled_from(["feature", "field", "action", "", "x"])
DIMS = st.lists(st.tuples(LABELS, st.integers(0, 200), st.integers(0, 2**32 - 1)), max_size=3)
FAST = settings(max_examples=300, deadline=None)


def _check_key(key):
    assert all(0 <= v < 2**53 for v in key) and key.nanosec < 1_000_000_000
    ManeuverCodec(5).encode_action(key, 1, False)  # whatever decodes can be answered


@FAST
@given(
    head=st.lists(HEADER_VALUES, min_size=0, max_size=6),
    body=st.lists(BODY_VALUES, max_size=80),
    dims=st.one_of(st.just(None), DIMS),
    offset=st.one_of(st.just(4), st.integers(0, 2**32 - 1)),
)
def test_fuzz_array_decoders_raise_only_spec_error(head, body, dims, offset):
    layout_dims = [("feature", 36, 36)] if dims is None else dims
    msg = _array([*head, *body], dims=layout_dims, offset=offset)
    decoders = {
        "observation": ObservationCodec(36).decode,
        "relevance": msg_spec.relevance_codec(3, 12).decode,
        "header": decode_header,
        "transition": TransitionCodec(36, 3).decode_transition,
        "step": msg_spec.StepCodec().decode_step,
    }
    for name, decode in decoders.items():
        try:
            out = decode(msg)
        except SpecError:
            continue
        _check_key(out if name == "header" else out[0])
        if name in ("observation", "transition"):
            state = out[1]
            assert np.isfinite(state).all() and np.abs(state).max(initial=0) <= 1
        if name == "transition":
            assert out.terminated in (True, False) and out.truncated in (True, False)


@FAST
@given(values=st.lists(st.integers(-(2**63), 2**63 - 1), max_size=8), stride=st.integers(0, 3))
def test_fuzz_maneuver_decoder_raises_only_spec_error(values, stride):
    msg = _array(values, dims=(("field", 2, stride),), cls=Int64MultiArray)
    try:
        key, action, explored = ManeuverCodec(3).decode(msg)
    except SpecError:
        return
    _check_key(key)
    assert 0 <= action < 3 and explored in (False, True)


ODD = st.one_of(
    st.none(),
    st.integers(),
    st.text(max_size=5),
    st.lists(st.text(max_size=2), max_size=5),
    st.lists(st.floats(), max_size=6),
)


@FAST
@given(data=ODD, offset=ODD, dim=ODD)
def test_fuzz_foreign_objects_raise_only_spec_error(data, offset, dim):
    """Duck-typed decoders fed objects that are not MultiArrays at all (a rosbags type of another topic)."""
    msg = SimpleNamespace(data=data, layout=SimpleNamespace(data_offset=offset, dim=dim))
    for decode in (ObservationCodec(2).decode, decode_header, ManeuverCodec(3).decode):
        with contextlib.suppress(SpecError):
            decode(msg)
    for payload in (data, offset):
        with contextlib.suppress(SpecError):
            msg_spec.decode_spec(String(data=str(payload)))


# ---------------------------------------------------------------------------------------------------- fuzz: bags
def _read_all(path):
    try:
        for message in read_bag(path, [REPLAY]):
            with contextlib.suppress(RecordingError, SpecError):
                TransitionCodec(36, 3).decode_transition(message.decode())
    except RecordingError:
        pass


@pytest.fixture(scope="module")
def bag_bytes(tmp_path_factory):
    bag = _bag(tmp_path_factory.mktemp("fuzz") / "b", rows=6)
    return next(bag.glob("*.mcap")).read_bytes(), (bag / "metadata.yaml").read_text()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    cut=st.floats(0.0, 1.0),
    flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=6),
    metadata=st.booleans(),
    junk=st.binary(max_size=64),
)
def test_fuzz_damaged_bags_raise_only_recording_error(bag_bytes, cut, flips, metadata, junk):
    data, meta = bag_bytes
    raw = bytearray(data[: int(cut * len(data))] + junk)
    for where, value in flips:
        if raw:
            raw[min(int(where * len(raw)), len(raw) - 1)] = value
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "b"
        bag.mkdir()
        (bag / "b_0.mcap").write_bytes(bytes(raw))
        if metadata:
            (bag / "metadata.yaml").write_text(meta)
        _read_all(bag)


@settings(max_examples=150, deadline=None)
@given(data=st.binary(max_size=200), magic=st.booleans())
def test_fuzz_arbitrary_bytes_raise_only_recording_error(data, magic):
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "b"
        bag.mkdir()
        (bag / "b_0.mcap").write_bytes((b"\x89MCAP0\r\n" if magic else b"") + data)
        _read_all(bag)
        with contextlib.suppress(RecordingError):
            BagMessage(REPLAY, FLOAT_TYPE, 0, data).decode()


def test_the_documented_range_is_the_enforced_one():
    """Issue 23, defect 5: values of ±1.0000000000000002 were decided by the policy (a hidden 1e-6 tolerance)."""
    codec, transitions = ObservationCodec(36), TransitionCodec(36, 3)
    edge = np.full(36, 1.0)
    edge[::2] = -1.0
    assert np.array_equal(codec.decode(codec.encode(StepKey(0, 0, 0, 0), edge))[1], edge)  # ±1 is in range
    for value in (np.nextafter(1.0, 2.0), np.nextafter(-1.0, -2.0)):
        state = edge.copy()
        state[7] = value
        with pytest.raises(SpecError, match="out of range"):
            codec.decode(codec.encode(StepKey(0, 0, 0, 0), state))
        with pytest.raises(SpecError, match="out of range"):
            transitions.decode_transition(
                transitions.encode_transition(StepKey(0, 0, 0, 0), state, 1, 0.0, edge, False, False)
            )


def test_the_bridge_observation_holds_the_range_exactly():
    """What makes the exact bound safe: observations are clipped in float64, and ±1 survives the float32 cast."""
    sim_bridge = pytest.importorskip("sim_bridge")
    env = sim_bridge.make("lane-change", road_engine="fast", duration=3, vehicles_count=30)
    obs, _ = env.reset(seed=3)
    states = [obs]
    for _ in range(3):
        obs, *_ = env.step(1)
        states.append(obs)
    codec = ObservationCodec(36)
    for state in states:
        codec.decode(codec.encode(StepKey(0, 0, 0, 0), state))  # never out of range
    assert max(np.abs(s).max() for s in states) <= 1.0
