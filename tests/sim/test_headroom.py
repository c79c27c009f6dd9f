"""The calibrated scenarios leave room to learn: lanes differ in speed, the ramp vehicle merges plausibly, and on
held-out seeds the expert reaches R_th while lane keeping does not and random actions crash (docs/scenarios.md).

The headroom test runs the real ``agrl headroom`` command on fewer episodes than the docs' table (50).
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np
import pytest

import sim_bridge
from agrl_ros.commands import headroom
from sim_bridge.observation import decode
from sim_bridge.reference import make_policy


def test_each_lane_draws_desired_speeds_from_its_band() -> None:
    env = sim_bridge.make("lane-change")
    env.reset(seed=3)
    base = env.unwrapped
    bands = base.config["lane_speeds"]
    seen = set()
    for _ in range(3):
        for v in base.traffic.vehicles:
            lane = v.lane_index[2]
            if v.lane_index == v.target_lane_index and abs(v.position[1] - 4.0 * lane) < 0.1:
                seen.add(lane)
        env.step(sim_bridge.SAFE_ACTION)
    for v in base.traffic.vehicles:
        assert any(lo <= v.target_speed <= hi for lo, hi in bands)
    spawned = [(v.lane_index[2], v.target_speed) for v in base.traffic.vehicles if v.lane_index == v.target_lane_index]
    in_band = [bands[lane][0] <= speed <= bands[lane][1] for lane, speed in spawned]
    assert np.mean(in_band) > 0.8 and len(seen) == 4  # MOBIL moves a few cars across; most keep their lane's band
    with pytest.raises(ValueError, match="lane_speeds has 4 bands for 3 lanes"):
        sim_bridge.make("lane-change", lanes_count=3).reset(seed=0)


def test_old_ids_are_refused_with_the_new_version_named() -> None:
    with pytest.raises(gym.error.DeprecatedEnv, match="LaneChange-v1"):
        gym.make("agrl/LaneChange-v0")


def test_decode_inverts_the_observation_scaling() -> None:
    env = sim_bridge.make("merging")
    obs, _ = env.reset(seed=1)
    base = env.unwrapped
    o = decode(obs, base.config["observation"])
    ego = base.vehicle
    assert o[0, 3] == pytest.approx(ego.velocity[0], abs=1e-4)
    leader = base.perceived.slots["left_leader"]
    if leader is not None:
        assert o[2, 1] == pytest.approx(leader.position[0] - ego.position[0], abs=1e-3)


def test_ramp_vehicle_merges_when_it_can_and_never_reverses() -> None:
    """With the ego out of the way (the expert moves left), the ramp vehicle merges in almost every episode."""
    merged, episodes = 0, 8
    for seed in range(episodes):
        env = sim_bridge.make("yielding")
        obs, _ = env.reset(seed=seed)
        base = env.unwrapped
        ramp, policy = base.ramp_vehicle, make_policy("expert", env)
        while True:
            obs, _, terminated, truncated, _ = env.step(policy(obs))
            assert ramp.speed >= 0.0
            if terminated or truncated:
                break
        merged += ramp.lane_index not in base.layout.ramp_lanes
    assert merged >= episodes - 1


@pytest.mark.slow  # whole expert episodes: not in scripts/test --quick
def test_expert_keeps_its_gaps_and_changes_lanes() -> None:
    """Lane change: the expert overtakes (changes lanes, drives faster than keep) and does not crash."""
    from agrl_ros.evaluation import run_episodes

    expert = run_episodes("expert", "lane-change", 3, seed=0)
    keep = run_episodes("keep", "lane-change", 3, seed=0)
    assert all(not r["collision"] for r in expert) and sum(r["lane_changes"] for r in expert) >= 2
    assert np.mean([r["avg_speed"] for r in expert]) > np.mean([r["avg_speed"] for r in keep]) + 1.0


@pytest.mark.slow  # the headroom table's episodes: not in scripts/test --quick
def test_headroom_inequalities_hold_on_held_out_seeds(capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(scenario=list(headroom.SCENARIOS), episodes=8, seed=0, workers=2, out=None, json=True)
    code = headroom.main(args)
    printed = capsys.readouterr().out
    result = json.loads(printed.strip().splitlines()[-1])
    failed = {s: [k for k, ok in c.items() if not ok] for s, c in result["checks"].items()}
    assert code == 0 and not any(failed.values()), (failed, printed)
