"""The fast engine stays bit-identical to stock under the calibrated (-v1) mechanisms, over long episodes.

tests/sim/test_fast_road.py compares short episodes of random actions. Here the rule-based expert drives long
enough for what the calibration added to happen: per-lane speed bands and the refill of the traffic window,
MOBIL with politeness, overtaking lane changes, and the ramp vehicle's gap acceptance and lane-end wait.
"""

from __future__ import annotations

import numpy as np
import pytest

import sim_bridge
from sim_bridge.reference import make_policy


def _trace(engine: str, scenario: str, seed: int, decisions: int) -> list[bytes]:
    env = sim_bridge.make(scenario, road_engine=engine)
    obs, _ = env.reset(seed=seed)
    policy = make_policy("expert", env)
    base = env.unwrapped
    out = []
    for _ in range(decisions):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        state = np.array([[*v.position, v.speed, v.heading, v.target_speed] for v in base.road.vehicles])
        lanes = repr([(v.lane_index, v.target_lane_index) for v in base.road.vehicles]).encode()
        out.append(obs.tobytes() + state.tobytes() + lanes + np.float64(reward).tobytes())
        if terminated or truncated:
            break
    env.close()
    return out


@pytest.mark.parametrize(("scenario", "decisions"), [("lane-change", 60), ("yielding", 25), ("merging", 25)])
def test_expert_episodes_are_bit_identical_on_both_engines(scenario: str, decisions: int) -> None:
    for seed in range(2):
        fast, stock = _trace("fast", scenario, seed, decisions), _trace("stock", scenario, seed, decisions)
        assert len(fast) == len(stock) >= min(decisions, 20)
        assert fast == stock, (
            f"{scenario} seed {seed}: first difference at decision "
            f"{next(i for i, (a, b) in enumerate(zip(fast, stock, strict=False)) if a != b)}"
        )


def test_the_ramp_vehicle_merged_in_the_compared_episodes() -> None:
    """The comparison above covers the gap-acceptance path: the ramp vehicle leaves the acceleration lane."""
    env = sim_bridge.make("yielding", road_engine="stock")
    merged = 0
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        policy, base = make_policy("expert", env), env.unwrapped
        for _ in range(25):
            obs, *_ = env.step(policy(obs))
        merged += base.ramp_vehicle.lane_index not in base.layout.ramp_lanes
    assert merged >= 1
