"""Eq. 27-32 on constructed numbers and on a constructed scene; episode metrics; the `agrl sim` command."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

import sim_bridge
from agrl_ros.commands import sim as sim_command
from sim_bridge.metrics import EpisodeMetrics
from sim_bridge.reward import (
    collision_cost,
    comfort_cost,
    merge_speed_cost,
    safe_distance_cost,
    speed_reward,
    step_reward,
)
from sim_bridge.roads import WIDTH


@pytest.mark.parametrize(
    ("d", "expected"), [(3.0, 0.2), (7.0, 0.12), (12.0, 0.0), (5.0, 0.2), (10.0, 0.0), (0.0, 0.2), (None, 0.0)]
)
def test_safe_distance_cost(d: float | None, expected: float) -> None:
    assert safe_distance_cost(d, alpha5=0.2) == pytest.approx(expected)


def test_speed_comfort_collision_merge_terms() -> None:
    assert speed_reward(15.0, 10.0, 20.0, 0.15) == pytest.approx(0.075)
    assert speed_reward(35.0, 10.0, 20.0, 0.15) == pytest.approx(0.15)  # clipped to [0, alpha1]
    assert speed_reward(2.0, 10.0, 20.0, 0.15) == 0.0
    assert comfort_cost(-3.0, True, 0.01, 0.05) == pytest.approx(0.08)
    assert collision_cost(True) == 1.0 and collision_cost(False) == 0.0
    assert merge_speed_cost(15.0, 25.0, 0.3) == pytest.approx(0.12)
    assert merge_speed_cost(None, 25.0, 0.3) == 0.0
    weights = {**sim_bridge.make("lane-change").unwrapped.config["reward"], "v_min": 10.0, "v_max": 20.0}
    reward, terms = step_reward(weights, 15.0, -3.0, True, 7.0, True, None)
    assert reward == pytest.approx(0.075 - 0.08 - 0.12 - 1.0)
    assert terms["safety_cost"] == pytest.approx(0.12)


def test_step_info_on_a_constructed_scene() -> None:
    """Ego closing on a leader: the step's safety cost is eq. 30 on the gap the ego ends the step at."""
    env = sim_bridge.make("lane-change")
    env.reset(seed=0)
    base = env.unwrapped
    base.road.vehicles = [base.vehicle]
    base.traffic.vehicles, base.traffic.max_count = [], 0
    ego = base.vehicle
    lane = ego.lane_index[2]
    leader = IDMVehicle(
        base.road, np.array([ego.position[0] + 5.0 + 14.0, lane * WIDTH]), speed=ego.speed, target_speed=ego.speed
    )
    base.road.vehicles.append(leader)
    _, reward, _, _, info = env.step(sim_bridge.SAFE_ACTION)
    gap = base.perceived.leader_gap(ego)
    assert info["safety_cost"] == pytest.approx(safe_distance_cost(gap, 0.2))
    assert set(info) >= {"speed", "comfort_cost", "safety_cost", "merge_cost", "collision", "lane_change"}
    assert info["speed"] == pytest.approx(ego.speed) and not info["lane_change"] and info["merge_cost"] == 0.0
    expected = info["speed_reward"] - info["comfort_cost"] - info["safety_cost"] - info["collision_cost"]
    assert reward == pytest.approx(expected)


def test_yielding_merge_cost_follows_the_ramp_vehicle() -> None:
    env = sim_bridge.make("yielding")
    env.reset(seed=0)
    _, _, _, _, info = env.step(sim_bridge.SAFE_ACTION)
    ramp = env.unwrapped.ramp_vehicle
    weights = env.unwrapped.config["reward"]
    assert info["merge_cost"] == pytest.approx(merge_speed_cost(ramp.speed, weights["v_max"], weights["alpha6"]))


def test_episode_metrics() -> None:
    metrics = EpisodeMetrics()
    metrics.add(
        1.0,
        {
            "speed": 20.0,
            "safety_cost": 0.1,
            "comfort_cost": 0.02,
            "merge_cost": 0.0,
            "collision": False,
            "lane_change": True,
            "time": 1.0,
        },
    )
    metrics.add(
        -0.5,
        {
            "speed": 10.0,
            "safety_cost": 0.2,
            "comfort_cost": 0.0,
            "merge_cost": 0.0,
            "collision": True,
            "lane_change": False,
            "time": 2.0,
            "success": False,
        },
    )
    row = metrics.summary()
    assert row["return"] == pytest.approx(0.5) and row["avg_speed"] == pytest.approx(15.0)
    assert row["steps"] == 2 and row["collision"] and not row["success"] and row["lane_changes"] == 1
    assert row["safety_cost"] == pytest.approx(0.3) and row["sim_time"] == 2.0
    assert set(EpisodeMetrics.KEYS) == set(row)


def test_sim_command_writes_a_gif(tmp_path, capsys) -> None:
    parser = argparse.ArgumentParser()
    sim_command.add_arguments(parser)
    path = tmp_path / "ep.gif"
    args = parser.parse_args(
        [
            "--scenario",
            "merging",
            "--policy",
            "random",
            "--max-steps",
            "3",
            "--video",
            str(path),
            "--set",
            "simulation_frequency=5",
        ]
    )
    assert sim_command.main(args) == 0
    assert path.stat().st_size > 1000
    assert "episode 0: return" in capsys.readouterr().out
