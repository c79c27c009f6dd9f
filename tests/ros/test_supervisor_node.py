"""The safety supervisor in a real decision node (issue 24), across real processes: under enforce a maneuver
that fails a rule is vetoed on decision/supervisor and another, passing one is sent; under monitor the
policy's maneuver is sent and the veto still published; under off nothing is published there. The attribution
arrays describe the policy's own choice in every mode, and decision/status counts the vetoes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
from agrl_ros.exploration import AttributionGuidedPolicy, EpsilonSchedule
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher, subscription
from agrl_ros.nodes.processes import NodeProcesses
from agrl_ros.seeds import held_out_seed
from agrl_ros.supervisor import Supervisor
from msg_spec import (
    TOPICS,
    ManeuverCodec,
    ObservationCodec,
    StepKey,
    action_names,
    decode_json,
    decode_supervisor,
    encode_json,
    feature_names,
    per_action_codec,
    spec_payload,
)
from msg_spec.observation import OBSERVATION

SCENARIO = "lane-change"
NAMESPACES = {"off": "/t_sup_off", "monitor": "/t_sup_monitor", "enforce": "/t_sup_enforce"}
UNSAFE, SAFE = StepKey(0, 0, 0, 0), StepKey(0, 1, 1, 0)
EXPLORED = (StepKey(1, 0, 2, 0), StepKey(1, 1, 3, 0), StepKey(1, 2, 4, 0))  # enforce only, exploration on
KEYS = ("maneuver", "supervisor", "q_values", "status", "policy")


def observation(**values: float) -> np.ndarray:
    """A lane-change observation in msg_spec's layout from physical values by feature name (metres, m/s),
    scaled by the default ranges; slots not named are empty (all zeros)."""
    ego = {"presence": None, "x": "boundary_range", "y": "boundary_range", "vx": "ego_speed_range"}
    other = {"presence": None, "x": "x_range", "y": "y_range", "vx": "speed_range"}
    obs = dict.fromkeys(feature_names(SCENARIO), 0.0)
    for name, value in values.items():
        slot, feature = name.split("__")
        scale = {"vy": "vy_range", "ax": "acc_range", **(ego if slot == "ego" else other)}[feature]
        obs[f"{slot}.{feature}"] = value if scale is None else value / OBSERVATION[scale]
    return np.clip(np.array(list(obs.values()), dtype=np.float32), -1.0, 1.0)


# The ego in the leftmost of four lanes (2 m from the left boundary, 14 m from the right) at 23 m/s, braking; in the
# lane to its right a car is alongside, its centre 4.4 m behind the ego's (the bodies overlap) and 1.4 m/s slower:
# changing right cuts into it (lane-change test episode 679 of seed 1, 6 decisions in, as
# `python -m agrl_ros.commands.safety --seed 1` plays it, rounded: the shipped policy changes right here, and that car
# hits it; docs/safety.md).
UNSAFE_STATE = observation(
    ego__presence=1,
    ego__x=2.0,
    ego__y=14.0,
    ego__vx=23.1,
    ego__ax=-2.1,
    leader__presence=1,
    leader__x=42.5,
    leader__y=1.2,
    leader__vx=-0.5,
    leader__vy=-3.3,
    right_leader__presence=1,
    right_leader__x=98.6,
    right_leader__y=2.0,
    right_leader__vx=-0.3,
    right_leader__vy=-5.0,
    right_follower__presence=1,
    right_follower__x=-4.4,
    right_follower__y=4.0,
    right_follower__vx=-1.4,
    right_follower__ax=-0.7,
)
# An ego on an empty road: nothing to hit.
SAFE_STATE = observation(ego__presence=1, ego__x=6.0, ego__y=10.0, ego__vx=25.2)
# Where exploration is switched on: the ego in the rightmost lane, a car 12 m ahead in the lane to its left and
# 7 m/s slower. The node's exploratory picks here include a change to the left, closing on it (target_front_ttc).
EXPLORE_STATE = observation(
    ego__presence=1,
    ego__x=14.0,
    ego__y=2.0,
    ego__vx=25.0,
    left_leader__presence=1,
    left_leader__x=12.0,
    left_leader__y=-4.0,
    left_leader__vx=-7.0,
)


@pytest.fixture(scope="module")
def offline():
    """What the shipped policy and the supervisor decide here without ROS, in the nodes' order (the greedy
    UNSAFE and SAFE, then, enforce only, exploration on and EXPLORE_STATE three times), with the node's seed and
    epsilon schedule."""
    checkpoint = load_checkpoint(shipped_policy_path(SCENARIO))
    policy = AttributionGuidedPolicy(checkpoint.model, checkpoint.feature_names, "euclidean", seed=0)
    schedule = EpsilonSchedule(1.0, 0.05, 5e-4)  # the node's defaults; t = decisions made
    supervisor = Supervisor(SCENARIO, "enforce")
    steps = [(UNSAFE, UNSAFE_STATE, 0.0), (SAFE, SAFE_STATE, 0.0)]
    steps += [(key, EXPLORE_STATE, schedule(2 + i)) for i, key in enumerate(EXPLORED)]
    decisions, verdicts = {}, {}
    for key, state, epsilon in steps:
        decisions[key] = policy.decide(state, epsilon)
        verdicts[key] = supervisor.check(state, decisions[key].q, decisions[key].action)
    assert verdicts[UNSAFE].vetoed and verdicts[UNSAFE].action != verdicts[UNSAFE].proposed, verdicts[UNSAFE]
    assert not verdicts[SAFE].vetoed, verdicts[SAFE]
    # the check is on the explored action, not argmax Q: one vetoed exploratory maneuver is not the greedy one
    assert any(
        decisions[k].explored and verdicts[k].vetoed and verdicts[k].proposed != int(np.argmax(decisions[k].q))
        for k in EXPLORED
    )
    return {"decisions": decisions, "verdicts": verdicts, "names": checkpoint.action_names}


@pytest.fixture(scope="module")
def nodes(offline):  # after the preconditions: they fail in seconds, the nodes take a while to start
    with AgrlClient("/", name="t_sup_client") as client, NodeProcesses() as procs:
        got = {mode: {k: [] for k in KEYS} for mode in NAMESPACES}
        for mode, ns in NAMESPACES.items():
            procs.start("decision_node", {"supervisor": mode}, namespace=ns, label=mode)
            for key in KEYS:
                subscription(client.node, key, got[mode][key].append, under=ns)
        procs.start("decision_node", {"supervisor": "enforced"}, namespace="/t_sup_bad", label="bad")
        pubs = {mode: publisher(client.node, "observation", under=ns) for mode, ns in NAMESPACES.items()}

        def matched() -> bool:  # the latched policy proves the node's writers know of this client's readers
            return all(got[m]["policy"] and pubs[m].get_subscription_count() for m in NAMESPACES) and all(
                client.node.count_publishers(TOPICS["supervisor"].name(ns)) == 1 for ns in NAMESPACES.values()
            )

        def answered(mode: str, n: int) -> bool:
            status = got[mode]["status"]
            return len(got[mode]["q_values"]) == n and bool(status) and decode_json(status[-1])["decisions"] == n

        logs = lambda: {m: procs.log(m)[-2000:] for m in NAMESPACES}  # noqa: E731
        assert client.spin_until(matched, 120.0), logs()  # four node processes start at once
        codec = ObservationCodec(len(UNSAFE_STATE))
        for mode in NAMESPACES:
            pubs[mode].publish(codec.encode(UNSAFE, UNSAFE_STATE, fresh=True))
            pubs[mode].publish(codec.encode(SAFE, SAFE_STATE, fresh=True))
        assert client.spin_until(lambda: all(answered(m, 2) for m in NAMESPACES), 20.0), logs()
        # exploration on (the node's one writable parameter): the exploratory maneuvers are checked too
        params = AsyncParameterClient(client.node, f"{NAMESPACES['enforce']}/decision_node")
        assert params.wait_for_services(10.0)

        def call(future):
            client.executor.spin_until_future_complete(future, 10.0)
            assert future.done(), "the decision node did not answer its parameter service"
            return future.result()

        assert call(params.set_parameters([Parameter("exploration", Parameter.Type.BOOL, True)])).results[0].successful
        switch = Parameter("supervisor", Parameter.Type.STRING, "off")
        got["parameter"] = {
            "described": call(params.describe_parameters(["supervisor"])).descriptors[0],
            "switched": call(params.set_parameters([switch])).results[0].successful,
        }
        for key in EXPLORED:
            pubs["enforce"].publish(codec.encode(key, EXPLORE_STATE, fresh=True))
        assert client.spin_until(lambda: answered("enforce", 2 + len(EXPLORED)), 20.0), logs()
        client.spin_until(lambda: False, 0.3)  # a veto of off would have arrived by now, with the arrays
        got["parameter"]["bad"] = (procs.wait("bad", 60.0), procs.log("bad"))
        yield got


def _maneuvers(got):
    return {key: (action, explored) for key, action, explored in (ManeuverCodec(3).decode(m) for m in got["maneuver"])}


def _vetoes(got):
    return dict(decode_supervisor(m, 3) for m in got["supervisor"])


def test_enforce_vetoes_the_unsafe_maneuver_and_sends_one_that_passes(nodes, offline):
    got, verdict = nodes["enforce"], offline["verdicts"][UNSAFE]
    veto = _vetoes(got)[UNSAFE]
    assert SAFE not in _vetoes(got)  # a decision that passed publishes nothing
    assert veto["mode"] == "enforce" and veto["rule"] == verdict.rule and veto["explored"] is False
    assert veto["proposed"] == verdict.proposed != veto["sent"] == verdict.action
    assert (veto["proposed_name"], veto["sent_name"]) == (
        offline["names"][verdict.proposed],
        offline["names"][verdict.action],
    )
    assert veto["margins"] == pytest.approx(verdict.margins) and veto["margins"][verdict.rule] <= 0
    maneuvers = _maneuvers(got)
    assert (maneuvers[UNSAFE], maneuvers[SAFE]) == ((verdict.action, False), (offline["verdicts"][SAFE].action, False))
    # the replacement passes every rule on the same observation
    assert not Supervisor(SCENARIO, "enforce").check(UNSAFE_STATE, proposed=veto["sent"]).vetoed


def test_enforce_checks_exploratory_maneuvers_too(nodes, offline):
    maneuvers, vetoes = _maneuvers(nodes["enforce"]), _vetoes(nodes["enforce"])
    for key in EXPLORED:
        decision, verdict = offline["decisions"][key], offline["verdicts"][key]
        assert maneuvers[key] == (verdict.action, decision.explored)
        assert (key in vetoes) == verdict.vetoed
        if verdict.vetoed:
            assert (vetoes[key]["proposed"], vetoes[key]["sent"]) == (decision.action, verdict.action)
            assert vetoes[key]["explored"] is decision.explored is True and vetoes[key]["rule"] == verdict.rule


def test_monitor_sends_the_policys_maneuver_and_still_publishes_the_veto(nodes, offline):
    got, verdict = nodes["monitor"], offline["verdicts"][UNSAFE]
    vetoes = _vetoes(got)
    assert list(vetoes) == [UNSAFE]
    assert vetoes[UNSAFE]["mode"] == "monitor" and vetoes[UNSAFE]["rule"] == verdict.rule
    assert vetoes[UNSAFE]["proposed"] == vetoes[UNSAFE]["sent"] == verdict.proposed
    assert vetoes[UNSAFE]["margins"] == pytest.approx(verdict.margins)
    assert _maneuvers(got) == {UNSAFE: (verdict.proposed, False), SAFE: (offline["verdicts"][SAFE].proposed, False)}


def test_off_publishes_no_veto(nodes, offline):
    got = nodes["off"]
    assert got["supervisor"] == []
    assert _maneuvers(got)[UNSAFE] == (offline["verdicts"][UNSAFE].proposed, False)


@pytest.mark.parametrize("mode", list(NAMESPACES))
def test_the_arrays_describe_the_policys_choice_and_status_counts_vetoes(nodes, offline, mode):
    got, verdicts = nodes[mode], offline["verdicts"]
    q = dict(per_action_codec(3).decode(m) for m in got["q_values"])
    assert int(np.argmax(q[UNSAFE])) == verdicts[UNSAFE].proposed  # the policy's, not the one sent
    checked = {"off": [], "monitor": [UNSAFE, SAFE], "enforce": [UNSAFE, SAFE, *EXPLORED]}[mode]
    vetoed = [verdicts[k] for k in checked if verdicts[k].vetoed]
    by_rule: dict[str, int] = {}
    for v in vetoed:
        by_rule[v.rule] = by_rule.get(v.rule, 0) + 1
    assert decode_json(got["status"][-1])["supervisor"] == {
        "mode": mode,
        "ranges": "default",  # no bridge has latched a spec here
        "checked": len(checked),
        "vetoes": len(vetoed),
        "replaced": len(vetoed) if mode == "enforce" else 0,
        "by_rule": by_rule,
        "no_lane": sum(verdicts[k].no_lane and not verdicts[k].vetoed for k in checked),
        "failures": 0,
    }
    assert json.loads(got["policy"][-1].data)["supervisor"] == mode


@pytest.mark.parametrize("mode", ["monitor", "off"])
def test_the_rules_decode_with_the_observation_ranges_of_the_bridges_spec(mode):
    """A bridge whose env scales x by 50 m, not 100, latches that in its spec: the monitor's veto has the margins the
    rules give with the spec's ranges (the right follower 2.2 m behind the ego, not 4.4), decision/status says
    whose ranges they are, and the scene markers draw the follower there and label the veto. With the supervisor
    off the markers and the status follow the spec all the same."""
    ranges = {**OBSERVATION, "x_range": 50.0}
    spec = spec_payload(SCENARIO, feature_names(SCENARIO), action_names(SCENARIO), ranges, 4)
    ns = f"/t_sup_spec_{mode}"
    with AgrlClient("/", name=f"t_sup_spec_{mode}_client") as client, NodeProcesses() as procs:
        got = {key: [] for key in ("supervisor", "status", "markers")}
        procs.start("decision_node", {"supervisor": mode}, namespace=ns, label="spec")
        for key, received in got.items():
            subscription(client.node, key, received.append, under=ns)
        publisher(client.node, "spec", under=ns).publish(encode_json(spec))  # latched, as the bridge's
        observations = publisher(client.node, "observation", under=ns)

        def following() -> bool:
            status = got["status"]
            return bool(status) and decode_json(status[-1])["supervisor"]["ranges"] == "spec"

        log = lambda: procs.log("spec")[-2000:]  # noqa: E731
        assert client.spin_until(lambda: following() and observations.get_subscription_count() > 0, 120.0), log()
        observations.publish(ObservationCodec(len(UNSAFE_STATE)).encode(UNSAFE, UNSAFE_STATE, fresh=True))
        assert client.spin_until(lambda: bool(got["markers"] and (got["supervisor"] or mode == "off")), 20.0), log()
    markers = {m.ns: m for m in got["markers"][0].markers}
    assert markers["right_follower"].pose.position.x == pytest.approx(-4.4 / OBSERVATION["x_range"] * 50.0)
    if mode == "off":
        assert got["supervisor"] == [] and "vetoed" not in markers["maneuver"].text
        return
    key, veto = decode_supervisor(got["supervisor"][0], 3)
    assert markers["maneuver"].text == f"{veto['proposed_name']}  vetoed: {veto['rule']}, sent {veto['sent_name']}"
    spec_rules = Supervisor.from_config(SCENARIO, spec, "monitor").check(UNSAFE_STATE, proposed=veto["proposed"])
    default_rules = Supervisor(SCENARIO, "monitor").check(UNSAFE_STATE, proposed=veto["proposed"])
    assert key == UNSAFE and veto["rule"] == spec_rules.rule and veto["margins"] == pytest.approx(spec_rules.margins)
    assert spec_rules.margins != pytest.approx(default_rules.margins)


def test_the_mode_is_fixed_at_start_and_a_bad_one_is_refused(nodes):
    parameter = nodes["parameter"]
    assert parameter["described"].read_only and "(one of: off, monitor, enforce)" in parameter["described"].description
    assert not parameter["switched"]  # no parameter call on the graph can switch the supervisor off
    code, log = parameter["bad"]
    assert code == 2 and "parameter supervisor='enforced': choose from off, monitor, enforce" in log, log[-2000:]


def test_the_demo_enforces_by_default_and_its_summary_shows_the_counts():
    """The demo's episode of reset seed held_out_seed(1, 679) is UNSAFE_STATE's: without the supervisor it crashes 7
    decisions in (docs/ros.md)."""
    demo = ["demo", "--episodes", "1", "--seed", str(held_out_seed(1, 679)), "--env", "duration=12", "--json"]
    proc = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", *demo],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.splitlines()[-1])
    counts = summary["supervisor"]
    assert counts["mode"] == "enforce" and counts["checked"] == summary["steps"] == 12
    assert summary["collision_rate"] == 0.0 and counts["replaced"] >= 1 and counts["failures"] == 0
    rules = ", ".join(f"{rule} {n}" for rule, n in sorted(counts["by_rule"].items()))
    line = (
        f"collision rate 0.00, supervisor enforce: {counts['vetoes']} vetoes, {counts['replaced']} replaced ({rules}), "
        f"{counts['no_lane']} into no lane"
    )
    assert "road_edge" not in counts["by_rule"]
    assert line in proc.stdout, proc.stdout
