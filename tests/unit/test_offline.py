"""agrl_ros.offline without a node: a bag's rejected rows are counted once (issue 23, defect 2), and the
passes learn from exactly the rows that fit."""

from __future__ import annotations

import logging

import numpy as np
from rclpy.serialization import serialize_message

import msg_spec
from agrl_ros.agents import build_agent
from agrl_ros.offline import ActorStream, TransitionIntake, train_offline
from agrl_ros.recording import BagWriter
from msg_spec import TOPICS, StepKey, TransitionCodec, encode_json, spec_payload

REPLAY, SPEC = TOPICS["replay"].name(), TOPICS["spec"].name()
FEATURES, ACTIONS = msg_spec.feature_names("lane-change"), msg_spec.action_names("lane-change")
SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8, "train_every": 50}


def _bag(path, rows):
    codec, zeros = TransitionCodec(36, 3), np.zeros(36)
    with BagWriter(path, {REPLAY: "std_msgs/msg/Float64MultiArray", SPEC: "std_msgs/msg/String"}) as writer:
        writer.write(SPEC, 1, serialize_message(encode_json(spec_payload("lane-change", FEATURES, ACTIONS))))
        for i, (step, bad) in enumerate(rows):
            msg = codec.encode_transition(StepKey(0, step, step, 0), zeros, 1, 0.1, zeros, False, False)
            if bad == "nan":
                msg.data[4 + 36 + 1] = float("nan")
            elif bad == "header":
                msg.data[1] = -1.0
            data = b"\x00\x01garbage" if bad == "cdr" else serialize_message(msg)
            writer.write(REPLAY, 10 + i, data)
    return path


def _intake():
    agent = build_agent("dueling", FEATURES, ACTIONS, "lane-change", 0, **SMALL)
    actors = {REPLAY: ActorStream("", REPLAY)}
    return TransitionIntake(agent, "lane-change", FEATURES, ACTIONS, actors, logging.getLogger("t_offline"))


def test_rejected_rows_are_not_also_missing(tmp_path):
    """600 good rows and 300 NaN-reward rows on contiguous headers used to report 290 missing."""
    rows = [(step, "nan" if step % 3 == 2 else None) for step in range(900)]
    intake = _intake()
    assert train_offline(intake, _bag(tmp_path / "bag", rows)) == 0
    assert (intake.rejected, intake.lost(), intake.agent.step_count) == (300, 0, 600)


def test_unreadable_headers_and_cdr_fill_their_gap_and_real_gaps_are_lost(tmp_path):
    """Rows 10 and 11 arrive with no readable header (garbage CDR, a negative step): not lost. Rows 20-24
    never arrive: lost."""
    bad = {10: "cdr", 11: "header"}
    rows = [(step, bad.get(step)) for step in range(60) if not 20 <= step < 25]
    intake = _intake()
    assert train_offline(intake, _bag(tmp_path / "bag", rows), epochs=1) == 0
    assert (intake.rejected, intake.lost(), intake.agent.step_count) == (2, 5, 53)


def test_a_stop_request_ends_the_pass_and_keeps_what_was_learned(tmp_path):
    rows = [(step, None) for step in range(200)]
    intake = _intake()
    asked = iter(range(10**6))
    assert train_offline(intake, _bag(tmp_path / "bag", rows), epochs=3, keep_going=lambda: next(asked) < 50) == 0
    assert intake.agent.step_count == 50
