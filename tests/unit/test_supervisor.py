"""The safety supervisor on constructed observations: what it vetoes, what it sends instead, and its modes."""

from __future__ import annotations

import numpy as np
import pytest

from agrl_ros.supervisor import MODES, RULES, Supervisor
from msg_spec.observation import LANE_WIDTH, OBSERVATION, decode
from msg_spec.topics import ACTION_NAMES, VEHICLE_SLOTS

LEFT, KEEP, RIGHT, FASTER, SLOWER = (ACTION_NAMES.index(n) for n in ACTION_NAMES)
ROW = {slot: i for i, slot in enumerate(VEHICLE_SLOTS)}


def observation(lane: int, v: float, vehicles: dict[str, tuple[float, float]], slots: int = 6) -> np.ndarray:
    """A scaled observation: the ego centred in ``lane`` at speed ``v``; ``vehicles``: slot → (dx, relative vx)."""
    r = OBSERVATION
    obs = np.zeros((slots, 6), dtype=np.float32)
    obs[0] = (1.0, (LANE_WIDTH * lane + LANE_WIDTH / 2) / r["boundary_range"], 0.0, v / r["ego_speed_range"], 0, 0)
    for slot, (dx, rel_vx) in vehicles.items():
        side = -LANE_WIDTH if slot.startswith("left") else LANE_WIDTH if slot.startswith("right") else 0.0
        obs[ROW[slot]] = (1.0, dx / r["x_range"], side / r["y_range"], rel_vx / r["speed_range"], 0.0, 0.0)
    return obs.reshape(-1)


# The ego in lane 1 of 4 at 25 m/s; a car 8 m behind in the left lane closes at 6 m/s: a left change would be hit.
CLOSE_LEFT_FOLLOWER = observation(1, 25.0, {"left_follower": (-8.0, 6.0), "leader": (60.0, 0.0)})


def test_a_lane_change_into_a_close_follower_is_vetoed_for_the_best_ranked_passing_maneuver():
    sup = Supervisor("lane-change")
    q = np.array([1.0, 0.2, 0.5])  # the policy wants left, then right, then keep
    verdict = sup.check(CLOSE_LEFT_FOLLOWER, q)
    assert verdict.vetoed and verdict.proposed == LEFT and verdict.rule == "target_rear_gap"
    assert verdict.margins["target_rear_gap"] <= 0 < verdict.margins["change_under_way"]
    assert verdict.action == RIGHT  # the right lane is empty: the policy's second choice passes
    assert sup.allowed(CLOSE_LEFT_FOLLOWER).tolist() == [False, True, True]
    assert not sup.check(CLOSE_LEFT_FOLLOWER, proposed=verdict.action).vetoed

    blocked = observation(1, 25.0, {"left_follower": (-8.0, 6.0), "right_follower": (-6.0, 3.0)})
    verdict = sup.check(blocked, q)
    assert verdict.action == KEEP and sup.allowed(blocked).tolist() == [False, True, False]


def test_a_far_or_slower_follower_passes():
    sup = Supervisor("lane-change")
    for follower in ((-40.0, 6.0), (-15.0, -2.0)):  # far enough, or falling behind
        verdict = sup.check(observation(1, 25.0, {"left_follower": follower}), np.array([1.0, 0.2, 0.5]))
        assert not verdict.vetoed and verdict.action == LEFT and verdict.rule == ""
        assert all(m > 0 for m in verdict.margins.values())


def test_speeding_up_behind_a_close_slow_leader_is_vetoed():
    sup = Supervisor("yielding")
    obs = observation(1, 25.0, {"leader": (12.0, -8.0), "left_follower": (-6.0, 4.0)})
    q = np.array([0.8, 0.1, 0.0, 1.0, 0.3])  # accelerate, then left (blocked), then decelerate
    verdict = sup.check(obs, q)
    assert verdict.vetoed and verdict.proposed == FASTER and verdict.rule == "front_ttc"
    assert verdict.action == SLOWER  # left fails the follower's gap, right is no lane (never chosen), keep ranks below
    allowed = sup.allowed(obs)
    assert allowed[SLOWER] and allowed[KEEP] and not allowed[FASTER] and not allowed[LEFT]
    assert allowed[RIGHT]  # into no lane from the rightmost lane: lane keep, which passes


def test_monitor_reports_the_veto_and_changes_nothing():
    q = np.array([1.0, 0.2, 0.5])
    enforce = Supervisor("lane-change", "enforce").check(CLOSE_LEFT_FOLLOWER, q)
    monitor = Supervisor("lane-change", "monitor").check(CLOSE_LEFT_FOLLOWER, q)
    assert monitor.vetoed and monitor.action == monitor.proposed == LEFT
    assert (monitor.rule, monitor.margins) == (enforce.rule, enforce.margins)


def test_off_evaluates_nothing():
    verdict = Supervisor("lane-change", "off").check(np.full(36, np.nan), np.array([1.0, 0.2, 0.5]))
    assert (verdict.proposed, verdict.action, verdict.rule, verdict.margins) == (LEFT, LEFT, "", {})
    assert not verdict.vetoed


@pytest.mark.parametrize("mode", ["monitor", "enforce"])
def test_a_lane_change_into_no_lane_is_lane_keep_and_no_veto(mode):
    sup = Supervisor("lane-change", mode)
    q = np.array([0.2, 0.5, 1.0])  # the policy presses right in the rightmost lane
    # Even behind a close, slow leader: lane keep has no leader rule (the ego's IDM keeps its distance).
    for obs in (observation(3, 25.0, {}), observation(3, 25.0, {"leader": (12.0, -8.0)})):
        verdict = sup.check(obs, q)
        assert verdict.no_lane and not verdict.vetoed and verdict.rule == ""
        assert verdict.action == verdict.proposed == RIGHT  # sent unchanged: the ego ignores it
        assert verdict.margins == sup.check(obs, proposed=KEEP).margins == {}
    left = sup.check(observation(0, 25.0, {}), proposed=LEFT)
    assert left.no_lane and not left.vetoed and left.action == LEFT
    other = sup.check(observation(0, 25.0, {}), proposed=RIGHT)  # a lane exists to the right
    assert not other.no_lane and set(other.margins) >= {"change_under_way", "target_rear_gap"}


def test_a_lane_change_into_no_lane_fails_with_lane_keep_and_is_replaced_as_any_veto():
    sup = Supervisor("merging")
    end = (20.0, -25.0)  # on the acceleration lane, its end 20 m ahead: lane keep fails lane_end
    obs = observation(2, 25.0, {"leader": end, "left_follower": (-40.0, 0.0), "left_leader": (40.0, 0.0)})
    verdict = sup.check(obs, np.array([-1.0, 0.5, 1.0, 0.2, 0.1]))  # right: off the acceleration lane
    assert verdict.no_lane and verdict.vetoed and verdict.rule == "lane_end"
    assert verdict.margins == sup.check(obs, proposed=KEEP).margins and verdict.action == LEFT
    monitor = Supervisor("merging", "monitor").check(obs, proposed=RIGHT)
    assert monitor.vetoed and monitor.rule == "lane_end" and monitor.action == RIGHT


def test_no_lane_follows_a_lane_change_under_way():
    sup = Supervisor("lane-change")
    quarter = LANE_WIDTH / 4 / OBSERVATION["boundary_range"]
    moving_right = 2.0 / OBSERVATION["vy_range"]
    obs = observation(0, 25.0, {})
    obs[1] += quarter  # a quarter lane right of lane 0's centre, moving right: heading for lane 1
    obs[4] = moving_right
    back = sup.check(obs, proposed=LEFT)  # the way back into lane 0 is a lane change
    assert not back.no_lane and back.rule == "change_under_way"
    obs = observation(2, 25.0, {})
    obs[1] += quarter
    obs[4] = moving_right  # heading for lane 3, the rightmost of 4: right again is into no lane
    assert sup.check(obs, proposed=RIGHT).no_lane and not sup.check(obs, proposed=RIGHT).vetoed


def test_without_q_the_fixed_safe_order_ranks_the_replacement():
    sup = Supervisor("yielding")
    obs = observation(1, 25.0, {"leader": (12.0, -8.0)})
    assert sup.check(obs, proposed=FASTER).action == KEEP
    with pytest.raises(ValueError, match="Q-values or its proposed maneuver"):
        sup.check(obs)


def test_at_the_lane_end_a_safe_merge_is_forced_and_an_unsafe_one_becomes_the_safest_maneuver():
    sup = Supervisor("merging")
    end = (20.0, -25.0)  # the acceleration lane's end 20 m ahead: a standing object in the leader slot
    q = np.array([-1.0, 1.0, -1.0, 0.5, 0.2])  # the policy would keep driving along the acceleration lane
    open_gap = observation(2, 25.0, {"leader": end, "left_follower": (-40.0, 0.0), "left_leader": (40.0, 0.0)})
    verdict = sup.check(open_gap, q)
    assert verdict.rule == "lane_end" and verdict.margins["lane_end"] <= 0 and verdict.action == LEFT
    assert sup.allowed(open_gap).tolist() == [True, False, False, False, False]

    closed = observation(2, 25.0, {"leader": end, "left_follower": (-6.0, 5.0)})
    assert not sup.allowed(closed).any()  # left would be hit, every other maneuver misses the merge
    verdict = sup.check(closed, q)
    assert verdict.rule == "lane_end" and verdict.action == KEEP  # a missed merge, not a crash: the safest

    sup_no_end = observation(2, 25.0, {"leader": (90.0, -25.0)})  # the end still far: driving on is fine
    assert not sup.check(sup_no_end, q).vetoed


def test_flat_and_slot_shaped_observations_agree():
    sup = Supervisor("lane-change")
    q = np.array([1.0, 0.2, 0.5])
    assert sup.check(CLOSE_LEFT_FOLLOWER, q) == sup.check(CLOSE_LEFT_FOLLOWER.reshape(6, 6), q)


def test_bad_mode_or_scenario_is_one_clear_error():
    with pytest.raises(ValueError, match="unknown supervisor mode 'on'; choose from off, monitor, enforce"):
        Supervisor("lane-change", "on")
    with pytest.raises(ValueError, match="unknown scenario 'highway'"):
        Supervisor("highway")
    assert MODES == ("off", "monitor", "enforce") and len(set(RULES)) == len(RULES)


def test_from_config_reads_the_ranges_and_lanes():
    ranges = {**OBSERVATION, "ego_speed_range": 50.0}
    sup = Supervisor.from_config("lane-change", {"observation": ranges, "lanes_count": 3})
    assert sup.lanes == 3 and sup.ranges == ranges
    assert sup.check(observation(2, 25.0, {}), proposed=RIGHT).no_lane  # lane 2 of 3 is the last
    assert not Supervisor("lane-change").check(observation(2, 25.0, {}), proposed=RIGHT).no_lane  # of 4: not


def test_decode_is_the_inverse_of_the_scaling():
    obs = observation(1, 25.0, {"leader": (30.0, -2.0)})
    rows = decode(obs)
    assert rows[0, 1] == pytest.approx(6.0) and rows[0, 3] == pytest.approx(25.0)
    assert rows[1, 1] == pytest.approx(30.0) and rows[1, 3] == pytest.approx(-2.0) and rows.shape == (6, 6)


def test_in_yielding_the_ramp_vehicle_counts_as_in_the_lane_it_merges_into():
    sup = Supervisor("yielding")
    obs = observation(0, 25.0, {}, slots=7)
    obs[36:42] = (1.0, 4.0 / OBSERVATION["x_range"], 6.0 / OBSERVATION["y_range"], 0.0, 0.0, 0.0)  # 4 m ahead
    verdict = sup.check(obs, proposed=RIGHT)
    assert verdict.rule == "target_front_gap" and verdict.action == KEEP
    obs[37] = 40.0 / OBSERVATION["x_range"]  # 40 m ahead: room to change in behind it
    assert not sup.check(obs, proposed=RIGHT).vetoed
    assert not sup.check(observation(0, 25.0, {}, slots=7), proposed=RIGHT).vetoed  # no ramp vehicle
