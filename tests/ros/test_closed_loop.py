"""The closed loop over real rclpy, in separate processes: episodes complete, attribution arrays have the
documented shape, malformed observations are answered with lane keep without crashing the node, and the
node's parameter services answer while it decides in lock step."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import (
    NO_KEY,
    SAFE_ACTION,
    ManeuverCodec,
    ObservationCodec,
    StepKey,
    per_action_codec,
    relevance_codec,
)

NS = "/t_loop"
FAST = {"road_engine": "fast", "duration": 6, "vehicles_count": 20}  # short episodes: the loop, not the driving
EPISODES = 2


@pytest.fixture(scope="module")
def loop():
    with AgrlClient(NS, name="t_loop_client") as client, NodeProcesses() as procs:
        store = {
            k: client.collect(k)
            for k in ("observation", "maneuver", "relevance", "sensitivity", "q_values", "step", "replay")
        }
        decider = procs.start("decision_node", namespace=NS)
        outputs = ("maneuver", "relevance", "sensitivity", "q_values")
        assert client.wait_for_publishers(outputs, 60.0), procs.log("decision_node")[-3000:]
        bridge = procs.start(
            "sim_bridge_node",
            {
                "episodes": EPISODES,
                "wait_for_subscribers": ["episode", "step", "replay", "observation:2"],
                "env": json.dumps(FAST),
            },
            namespace=NS,
        )
        ends = client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        client.spin_until(lambda: False, 0.5)  # the last attribution arrays
        assert bridge.wait(10) == 0, procs.log("sim_bridge_node")[-3000:]
        yield {"client": client, "procs": procs, "decider": decider, "ends": ends, **store}


def test_closed_loop_completes_episodes(loop):
    ends = loop["ends"]
    assert len(ends) == EPISODES, loop["procs"].log("sim_bridge_node")[-3000:]
    for e in ends:
        for key in (
            "return",
            "success",
            "collision",
            "avg_speed",
            "safety_cost",
            "comfort_cost",
            "merge_cost",
            "steps",
            "decision_latency_p50_ms",
        ):
            assert key in e
        assert e["steps"] >= 1 and e["decision_timeouts"] == 0 and e["rejected_maneuvers"] == 0
        assert e["decision_latency_p50_ms"] < 1000
    steps = sum(e["steps"] for e in ends)
    assert len(loop["step"]) == steps and len(loop["replay"]) == steps


def test_subscriber_receives_attribution_arrays(loop):
    observations = [ObservationCodec(36).decode(m)[0] for m in loop["observation"]]
    relevance = [relevance_codec(3, 36).decode(m) for m in loop["relevance"]]
    assert len(relevance) == len(observations) > 0
    labels = [(d.label, d.size, d.stride) for d in loop["relevance"][0].layout.dim]
    assert labels == [("action", 3, 108), ("feature", 36, 36)]
    assert [k for k, _ in relevance] == observations  # every decision tied to its observation
    assert all(r.shape == (3, 36) and np.isfinite(r).all() for _, r in relevance)
    for key in ("sensitivity", "q_values"):
        arrays = [per_action_codec(3).decode(m) for m in loop[key]]
        assert [k for k, _ in arrays] == observations
        assert all(a.shape == (3,) and np.isfinite(a).all() for _, a in arrays)
    # the maneuver is the greedy action of the published Q-values
    q = {k: a for k, a in (per_action_codec(3).decode(m) for m in loop["q_values"])}
    for m in loop["maneuver"]:
        key, action, explored = ManeuverCodec(3).decode(m)
        assert not explored and action == int(np.argmax(q[key]))


def _raw(values, dims=(("feature", 36),), offset=4):
    msg = Float64MultiArray()
    dim = [MultiArrayDimension(label=label, size=size, stride=size) for label, size in dims]
    msg.layout = MultiArrayLayout(dim=dim, data_offset=offset)
    msg.data = [float(v) for v in values]
    return msg


def test_malformed_observations_get_lane_keep(loop):
    client, procs = loop["client"], loop["procs"]
    maneuvers = loop["maneuver"]
    pub = publisher(client.node, "observation")
    good = np.zeros(36)
    cases = {  # name: (message, key the answer must carry)
        "wrong length": (_raw([9, 0, 0, 0, *good[:-1]]), StepKey(9, 0, 0, 0)),
        "nan": (_raw([9, 1, 0, 0, math.nan, *good[1:]]), StepKey(9, 1, 0, 0)),
        "inf": (_raw([9, 2, 0, 0, *good[:-1], math.inf]), StepKey(9, 2, 0, 0)),
        "out of range": (_raw([9, 3, 0, 0, 3.0, *good[1:]]), StepKey(9, 3, 0, 0)),
        "unknown layout": (_raw([9, 4, 0, 0, *good], dims=(("pixels", 36),)), StepKey(9, 4, 0, 0)),
        "no header": (_raw(good, offset=0), NO_KEY),
    }
    for name, (msg, key) in cases.items():
        before = len(maneuvers)
        pub.publish(msg)
        assert client.spin_until(lambda b=before: len(maneuvers) > b, 10.0), f"no answer to {name}"
        answer_key, action, explored = (
            ManeuverCodec(3).decode(maneuvers[-1])
            if key != NO_KEY
            else (StepKey(*[int(v) for v in maneuvers[-1].data[:4]]), int(maneuvers[-1].data[4]), False)
        )
        assert (answer_key, action, explored) == (key, SAFE_ACTION, False), name
    assert loop["decider"].poll() is None, "the decision node died"
    before = len(maneuvers)
    pub.publish(ObservationCodec(36).encode(StepKey(9, 9, 1, 0), good))  # still decides normally afterwards
    assert client.spin_until(lambda: len(maneuvers) > before, 10.0)
    assert ManeuverCodec(3).decode(maneuvers[-1])[0] == StepKey(9, 9, 1, 0)
    log = procs.log("decision_node")
    for reason in ("wrong length", "NaN or Inf", "out of range", "unknown layout"):
        assert reason in log, reason


def test_parameters_are_described_and_exploration_switches_at_run_time(loop):
    client, maneuvers = loop["client"], loop["maneuver"]
    params = AsyncParameterClient(client.node, "decision_node")
    assert params.wait_for_services(10.0)

    def call(future):
        client.executor.spin_until_future_complete(future, 10.0)
        assert future.done(), "the decision node did not answer its parameter service"
        return future.result()

    described = call(params.describe_parameters(["exploration", "metric"])).descriptors
    assert "attribution-guided exploration" in described[0].description and not described[0].read_only
    assert "one of: euclidean" in described[1].description and described[1].read_only
    pub = publisher(client.node, "observation")
    states = np.random.default_rng(0).uniform(-0.5, 0.5, (12, 36))
    states[:, ::6] = 1.0

    def explored(switch: bool, episode: int) -> list[bool]:
        assert call(params.set_parameters([Parameter("exploration", value=switch)])).results[0].successful
        flags = []
        for step, state in enumerate(states):
            before = len(maneuvers)
            pub.publish(ObservationCodec(36).encode(StepKey(episode, step, step, 0), state))
            assert client.spin_until(lambda b=before: len(maneuvers) > b, 10.0)
            flags.append(ManeuverCodec(3).decode(maneuvers[-1])[2])
        return flags

    assert sum(explored(True, 20)) >= 6, "epsilon starts at 1.0 and has decayed little"
    assert not any(explored(False, 21)), "greedy again"
