"""The supervisor on real highway-env observations and in real evaluation episodes (docs/safety.md).

The rules' fast path is compared with a slow explicit version written here from docs/safety.md, the shared
decode with the simulator's own kinematics, and the expert's actions (which now come from the shared rules)
with actions recorded before the rules moved to ``msg_spec.driving``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from highway_env.road.lane import StraightLane

import sim_bridge
from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
from agrl_ros.evaluation import greedy_policy, run_episodes
from agrl_ros.seeds import held_out_seed
from agrl_ros.supervisor import RULES, Supervisor
from agrl_ros.training import make_env
from msg_spec.observation import LANE_WIDTH, OBSERVATION, decode
from sim_bridge.reference import Expert

# The expert's action at every step of these episodes (fast engine, reset seed as given; 10 % of the steps
# executed a seeded random action instead, so the states are not only the expert's own), recorded at commit
# 522c2f2's parent, before the expert's rules moved to msg_spec.driving.
EXPERT_ACTIONS = {
    ("lane-change", 11): (
        "1111111111111111111111111111111111111111011110111111111111111110111101111111111111111111111111111111111111111"
    ),
    ("lane-change", 12): (
        "1101101111111111111111111111111111111111111111111111111111101211011111111111101111111101111111111111"
        "111111101111111111110111111111111111111"
    ),
    ("yielding", 11): "03333033333333333113333333333333333333133333333333333333333333333303333333111111",
    ("yielding", 12): "44033333333330333333333330333333333333333333333333333333333333333111111111113331",
    ("merging", 11): "33330333333333333333333333333333333333333333333333",
    ("merging", 12): "33330333333330333333333333330333333333333333333333",
    ("merging", 13): "33334444311",
}
ENV = {"road_engine": "jit"}


def test_the_expert_drives_as_before_the_rules_moved():
    for (scenario, seed), recorded in EXPERT_ACTIONS.items():
        env = sim_bridge.make(scenario, road_engine="fast")
        expert = Expert(scenario, env.unwrapped.config)
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        actions = []
        while True:
            action = expert(obs)
            actions.append(str(action))
            explore = rng.random() < 0.1
            other = int(rng.integers(env.unwrapped.action_space.n)) if explore else action
            obs, _, terminated, truncated, _ = env.step(other)
            if terminated or truncated:
                break
        env.close()
        assert "".join(actions) == recorded, (scenario, seed)


def _driven_observations(scenario: str, episodes: int, seed: int = 5) -> list[tuple[np.ndarray, dict]]:
    """Observations of the expert with 20 % random actions (crowded and odd states too), each with the
    simulator's own kinematics of the vehicle in every slot then: (x, y, vx, lane id) or None."""
    env = sim_bridge.make(scenario, road_engine="fast")
    expert = Expert(scenario, env.unwrapped.config)
    rng = np.random.default_rng(seed)
    out = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed * 100 + episode)
        while True:
            slots = env.unwrapped.perceived.slots
            kinematics = {
                name: None if e is None else (*e.position, e.velocity[0], e.lane_index[2]) for name, e in slots.items()
            }
            out.append((obs, kinematics))
            action = int(rng.integers(env.unwrapped.action_space.n)) if rng.random() < 0.2 else expert(obs)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    env.close()
    return out


def test_decode_gives_back_the_simulators_kinematics():
    assert LANE_WIDTH == StraightLane.DEFAULT_WIDTH and sim_bridge.config.OBSERVATION is OBSERVATION
    r = OBSERVATION
    checked = 0
    for scenario in ("lane-change", "yielding"):
        for obs, slots in _driven_observations(scenario, 2)[:300]:
            rows = decode(obs)
            ego = slots["ego"]
            assert rows[0, 3] == pytest.approx(ego[2], abs=1e-5 * r["ego_speed_range"])
            # the left boundary is half a lane left of lane 0's centre (y = 0)
            assert rows[0, 1] == pytest.approx(ego[1] + LANE_WIDTH / 2, abs=1e-5 * r["boundary_range"])
            for i, name in enumerate(("leader", "left_leader", "left_follower", "right_leader", "right_follower"), 1):
                other = slots[name]
                assert (other is None) == (rows[i, 0] == 0.0)
                if other is None:
                    continue
                dx, dvx = other[0] - ego[0], other[2] - ego[2]
                if abs(dx) < r["x_range"] and abs(dvx) < r["speed_range"]:  # not clipped
                    assert rows[i, 1] == pytest.approx(dx, abs=1e-5 * r["x_range"])
                    assert rows[i, 3] == pytest.approx(dvx, abs=1e-5 * r["speed_range"])
                    checked += 1
    assert checked > 300


def slow_margins(scenario: str, o: np.ndarray, action: int, lanes: int) -> dict[str, float]:
    """docs/safety.md's rules written out on the decoded observation ``o``, one maneuver at a time."""
    v, vy, left = o[0, 3], o[0, 4], o[0, 1]
    lane = round((left - 2.0) / 4.0)
    offset = (left - 2.0) - 4.0 * lane
    margin, headway, braking, ttc_min, front_headway, change_time = 1.0, 0.0, 6.0, 1.25, 0.5, 2.0
    merging = scenario == "merging"

    def ttc(gap: float, closing: float) -> float:
        return min(gap / closing, 100.0) if closing > 0 else 100.0

    def lane_end() -> dict[str, float]:
        p, dx, rel = o[1, 0], o[1, 1], o[1, 3]
        if not (merging and lane >= lanes and p > 0.5 and (v + rel < 0.5 or rel <= -0.99 * 20.0)):
            return {}
        return {"lane_end": (dx - 5.0) - (5.0 + v * change_time)}

    out: dict[str, float] = {}
    if action in (0, 2):
        out["change_under_way"] = 2.0 if abs(vy) <= 0.5 else (-offset if vy > 0 else offset)
        leaders, followers = [o[2] if action == 0 else o[4]], [o[3] if action == 0 else o[5]]
        target = lane - 1 if action == 0 else lane + 1
        if scenario == "yielding" and target == lanes - 1 and o[6, 0] > 0.5:  # the ramp vehicle merges there
            (leaders if o[6, 1] > 0 else followers).append(o[6])
        out["target_front_gap"] = out["target_front_ttc"] = 100.0
        for lead in (row for row in leaders if row[0] > 0.5):
            gap, closing = lead[1] - 5.0, -lead[3]
            need = margin + headway * v + max(closing, 0) ** 2 / (2 * braking)
            out["target_front_gap"] = min(out["target_front_gap"], gap - need)
            out["target_front_ttc"] = min(out["target_front_ttc"], ttc(gap, closing) - ttc_min)
        out["target_rear_gap"] = out["target_rear_ttc"] = 100.0
        for follow in (row for row in followers if row[0] > 0.5):
            gap, closing = -follow[1] - 5.0, follow[3]
            need = margin + headway * (v + closing) + max(closing, 0) ** 2 / (2 * braking)
            out["target_rear_gap"] = min(out["target_rear_gap"], gap - need)
            out["target_rear_ttc"] = min(out["target_rear_ttc"], ttc(gap, closing) - ttc_min)
        if action == 2 and merging:
            out |= lane_end()
        return out
    out = lane_end()
    if action == 3:
        p, dx, rel = o[1, 0], o[1, 1], o[1, 3]
        if p > 0.5 and not (merging and (v + rel < 0.5 or rel <= -0.99 * 20.0)):
            out["front_ttc"] = ttc(dx - 5.0, -rel) - ttc_min
            out["front_headway"] = min((dx - 5.0) / v if v > 0 else math.inf, 100.0) - front_headway
        else:
            out["front_ttc"], out["front_headway"] = 100.0, 100.0
    return out


def slow_no_lane(scenario: str, o: np.ndarray, action: int, lanes: int) -> bool:
    """A lane change into no lane beyond the lane the ego is in, or heads for while a change is under way."""
    if action not in (0, 2):
        return False
    v_y, left = o[0, 4], o[0, 1]
    if scenario == "merging" and left > 4.0 * (lanes + 0.5) + 0.5:  # on the ramp
        return True
    lane = round((left - 2.0) / 4.0)
    offset = (left - 2.0) - 4.0 * lane
    if v_y > 0.5 and offset > 0:
        lane += 1
    elif v_y < -0.5 and offset < 0:
        lane -= 1
    return lane <= 0 if action == 0 else lane >= lanes - 1


@pytest.mark.parametrize("scenario", ["lane-change", "yielding", "merging"])
def test_the_check_equals_the_slow_explicit_rules_on_real_observations(scenario):
    sup = Supervisor(scenario)
    rng = np.random.default_rng(0)
    states = _driven_observations(scenario, {"lane-change": 5, "yielding": 8, "merging": 12}[scenario])
    assert len(states) > 400
    vetoes = ignored = 0
    for obs, _ in states:
        o = decode(obs)
        no_lane = {a: slow_no_lane(scenario, o, a, sup.lanes) for a in range(sup.n_actions)}
        slow = {a: slow_margins(scenario, o, 1 if no_lane[a] else a, sup.lanes) for a in range(sup.n_actions)}
        passing = [a for a in range(sup.n_actions) if all(m > 0 for m in slow[a].values())]
        for a in range(sup.n_actions):
            fast = sup.judged(sup.scene(obs), a)
            assert fast.keys() == slow[a].keys() and sup.into_no_lane(sup.scene(obs), a) == no_lane[a]
            np.testing.assert_allclose([fast[k] for k in fast], [slow[a][k] for k in fast], rtol=1e-9, atol=1e-9)
        assert sup.allowed(obs).tolist() == [a in passing for a in range(sup.n_actions)]
        q = rng.standard_normal(sup.n_actions)
        verdict = sup.check(obs, q)
        first = next((rule for rule in RULES if slow[verdict.proposed].get(rule, 1.0) <= 0), "")
        assert verdict.rule == first and verdict.no_lane == no_lane[verdict.proposed]
        if not first:
            assert verdict.action == verdict.proposed  # a lane change into no lane too: sent as it is
        elif any(a in passing for a in range(sup.n_actions) if not no_lane[a]):
            assert verdict.action == max((a for a in passing if not no_lane[a]), key=lambda a: q[a])
        vetoes += bool(first)
        ignored += no_lane[verdict.proposed] and not first
    assert vetoes > 10 and ignored > 50  # random proposals: the rules fire, and lane changes meet the edge


@pytest.mark.parametrize("scenario", ["lane-change", "yielding", "merging"])
@pytest.mark.parametrize("engine", ["jit", "fast"])
def test_a_lane_change_into_no_lane_drives_as_lane_keep(scenario, engine):
    """Why the supervisor passes it unchanged: the same episode with each such change sent, or replaced by lane
    keep, gives the same observations, rewards and costs, and the change never starts a lane change."""
    act = greedy_policy(load_checkpoint(shipped_policy_path(scenario)).model)
    env = make_env(scenario, {"road_engine": engine, "duration": 30})
    sup = Supervisor.from_config(scenario, env.unwrapped.config, "monitor")
    runs, no_lane = [], 0
    try:
        for replace in (False, True):
            obs, _ = env.reset(seed=held_out_seed(1, 1))
            trace = [obs]
            while True:
                action = act(obs)
                ignored = sup.check(obs, proposed=action).no_lane
                no_lane += ignored and not replace
                obs, reward, terminated, truncated, info = env.step(1 if replace and ignored else action)
                assert not (ignored and info["lane_change"])
                trace += [obs, np.array([reward, info["comfort_cost"], info["acceleration"]])]
                if terminated or truncated:
                    break
            runs.append(trace)
    finally:
        env.close()
    assert no_lane >= 5  # the shipped policy does press into no lane here
    assert len(runs[0]) == len(runs[1]) and all(np.array_equal(a, b) for a, b in zip(*runs, strict=True))


def test_monitor_changes_no_episode_and_enforce_prevents_a_collision():
    # Test episode 679 of seed 1 of lane change (docs/safety.md; the shipped policy has no collision on 300
    # validation episodes): 6 decisions in, the policy changes right into a car alongside, 4.4 m behind.
    model = load_checkpoint(shipped_policy_path("lane-change")).model
    args = ("lane-change", 1, 1, {**ENV, "duration": 10})
    off = run_episodes(model, *args, first_episode=679)
    monitor = run_episodes(model, *args, supervisor="monitor", first_episode=679)
    enforce = run_episodes(model, *args, supervisor="enforce", first_episode=679)
    assert off[0]["collision"] and off[0]["steps"] == 7
    assert {k: v for k, v in monitor[0].items() if not k.startswith("vetoes") and k != "no_lane"} == off[0]
    assert monitor[0]["vetoes"] >= 1 and all(rule.startswith("target_rear") for rule in monitor[0]["vetoes_by_rule"])
    assert not enforce[0]["collision"] and enforce[0]["steps"] == 10
    assert enforce[0]["vetoes"] >= 1


def test_agrl_eval_reports_the_supervisor():
    run = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "eval", "--policy", "expert", "--scenario", "merging"]
        + ["--episodes", "2", "--supervisor", "enforce", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "  supervisor      enforce: " in run.stdout
    result = json.loads(run.stdout.strip().splitlines()[-1])
    sup = result["supervisor"]
    assert sup["mode"] == "enforce" and sup["decisions"] == result["metrics"]["steps"]["mean"] * 2
    assert sup["vetoes"] == sum(sup["vetoes_by_rule"].values())
    assert "road_edge" not in sup["vetoes_by_rule"] and isinstance(sup["no_lane"], int)
