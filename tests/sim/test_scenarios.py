"""The three scenarios on real highway-env: registration, observation layout and slots, actions, episodes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

import sim_bridge
from sim_bridge.roads import WIDTH

NAMES = list(sim_bridge.SCENARIOS)


def empty(env: gym.Env) -> sim_bridge.base.AgrlEnv:
    """The unwrapped env with every vehicle but the ego removed, and no refill."""
    base = env.unwrapped
    base.road.vehicles = [base.vehicle]
    base.traffic.vehicles = []
    base.traffic.max_count = 0
    return base


def place(base, x: float, lane: int, speed: float = 20.0) -> IDMVehicle:
    v = IDMVehicle(base.road, np.array([x, lane * WIDTH]), speed=speed, target_speed=speed)
    base.road.vehicles.append(v)
    return v


@pytest.mark.parametrize("name", NAMES)
def test_registered_and_passes_env_checker(name: str) -> None:
    env = gym.make(sim_bridge.SCENARIOS[name])
    check_env(env.unwrapped, skip_render_check=True)
    assert sim_bridge.make(name).spec.id == sim_bridge.make(sim_bridge.SCENARIOS[name]).spec.id


def test_specs_carry_the_episode_length_and_r_th() -> None:
    from agrl_ros.hyperparams import CONVERGENCE

    lengths = {"lane-change": 200, "yielding": 80, "merging": 50}  # duration [s] x 1 decision/s (docs/scenarios.md)
    for name, env_id in sim_bridge.SCENARIOS.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == lengths[name] and spec.reward_threshold == CONVERGENCE[name].threshold


@pytest.mark.parametrize(("frequency", "duration"), [(1, 7), (3, 5), (2, 4.7)])
def test_the_time_limit_ends_an_episode_on_the_step_the_env_ends_it(frequency: int, duration: float) -> None:
    """The TimeLimit wrapper and the env's own end agree, also where 1/f does not add up to the duration exactly."""
    env = sim_bridge.make(
        "lane-change", road_engine="fast", policy_frequency=frequency, simulation_frequency=15, duration=duration
    )
    env.reset(seed=3)
    steps, done, info = 0, False, {}
    while not done:
        _, _, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
        steps, done = steps + 1, terminated or truncated
    if not terminated:  # a crash may end it first; otherwise the env's own truncation (it sets success) ended it
        assert steps == env.spec.max_episode_steps and "success" in info
    env.close()


@pytest.mark.processes
def test_gym_make_without_importing_sim_bridge() -> None:
    """Gymnasium >= 1.0 has no plugin entry points: its "module:id" form imports the registering module."""
    import subprocess
    import sys

    code = "import gymnasium as gym; e = gym.make('sim_bridge:agrl/LaneChange-v1'); print(e.spec.max_episode_steps)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "200", result.stderr


@pytest.mark.parametrize(("name", "size", "actions"), [("lane-change", 36, 3), ("yielding", 42, 5), ("merging", 36, 5)])
def test_observation_layout_and_range(name: str, size: int, actions: int) -> None:
    env = sim_bridge.make(name)
    base = env.unwrapped
    assert env.observation_space.shape == (size,) and env.action_space.n == actions
    assert len(base.feature_names) == size and base.feature_names[:6] == tuple(
        f"ego.{f}" for f in sim_bridge.FEATURES_PER_VEHICLE
    )
    assert base.feature_names[2 * 6 + 3] == "left_leader.vx"
    assert base.action_names == sim_bridge.ACTION_NAMES[:actions]
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=3)
    seen = [obs]
    for _ in range(15):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(actions)))
        seen.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
    seen = np.stack(seen)
    assert seen.dtype == np.float32 and np.all(np.abs(seen) <= 1.0)
    presence = seen.reshape(len(seen), -1, 6)
    assert set(np.unique(presence[..., 0])) <= {0.0, 1.0}
    absent = presence[..., 0] == 0
    assert np.all(presence[absent] == 0.0), "an absent vehicle is all zeros"
    assert np.all(presence[:, 0, 0] == 1.0), "the ego is always present"


def test_slot_assignment_on_placed_traffic() -> None:
    env = sim_bridge.make("lane-change")
    env.reset(seed=0)
    base = empty(env)
    ego = base.vehicle
    ego.position[:] = (500.0, 1 * WIDTH)
    ego.on_state_update()
    ego.speed = 20.0
    leader = place(base, 520.0, 1, speed=18.0)
    left_leader = place(base, 530.0, 0)
    left_follower = place(base, 485.0, 0)
    place(base, 650.0, 2)  # right leader beyond the 100 m perception range: absent
    right_follower = place(base, 490.0, 2, speed=25.0)
    place(base, 540.0, 3)  # two lanes away: in no slot
    perceived = base._observe()
    slots = perceived.slots
    assert slots["leader"] is leader and slots["left_leader"] is left_leader
    assert slots["left_follower"] is left_follower and slots["right_follower"] is right_follower
    assert slots["right_leader"] is None
    obs = perceived.obs.reshape(6, 6)
    cfg = base.config["observation"]
    np.testing.assert_allclose(
        obs[0, :3], [1.0, 6.0 / cfg["boundary_range"], 10.0 / cfg["boundary_range"]], atol=1e-6
    )  # lane 1 centre: 6 m to the left edge, 10 m to the right edge
    np.testing.assert_allclose(obs[1, :4], [1.0, 20.0 / cfg["x_range"], 0.0, -2.0 / cfg["speed_range"]], atol=1e-6)
    np.testing.assert_allclose(obs[2, 1:3], [30.0 / cfg["x_range"], -WIDTH / cfg["y_range"]], atol=1e-6)
    np.testing.assert_allclose(obs[3, 1], -15.0 / cfg["x_range"], atol=1e-6)
    np.testing.assert_allclose(
        obs[5, 1:4], [-10 / cfg["x_range"], WIDTH / cfg["y_range"], 5 / cfg["speed_range"]], atol=1e-6
    )
    assert np.all(obs[4] == 0.0)
    assert perceived.leader_gap(ego) == pytest.approx(15.0)


@pytest.mark.parametrize(("lane", "action"), [(0, 0), (3, 2)])
def test_lane_change_off_the_road_does_nothing(lane: int, action: int) -> None:
    env = sim_bridge.make("lane-change")
    env.reset(seed=0)
    base = empty(env)
    ego = base.vehicle
    ego.position[:] = (500.0, lane * WIDTH)
    ego.on_state_update()
    ego.target_lane_index = ego.lane_index
    obs, _, terminated, _, info = env.step(action)
    assert not info["lane_change"] and not terminated
    assert ego.target_lane_index[2] == lane and ego.lane_index[2] == lane
    obs = obs.reshape(6, 6)
    side = slice(2, 4) if lane == 0 else slice(4, 6)
    assert np.all(obs[side] == 0.0)
    _, _, _, _, info = env.step(2 - action)  # the other way is a real lane change
    assert info["lane_change"] and ego.target_lane_index[2] == (1 if lane == 0 else 2)


def test_ramp_vehicle_is_blind_to_main_road_until_acceleration_lane() -> None:
    env = sim_bridge.make("yielding")
    env.reset(seed=0)
    base = empty(env)
    layout = base.layout
    ramp = base.ramp_vehicle
    base.road.vehicles = [ramp]  # ego parked off the scene: it must not matter
    lane = base.road.network.get_lane(("k", "b", 0))
    ramp.position[:] = lane.position(70.0, 0.0)
    ramp.heading = lane.heading_at(70.0)
    ramp.speed = 20.0
    ramp.on_state_update()
    ramp.target_lane_index = ramp.lane_index
    assert ramp.blind

    stock = IDMVehicle(base.road, ramp.position.copy(), ramp.heading, ramp.speed, target_speed=ramp.target_speed)

    def acceleration(vehicle: IDMVehicle, main_road: list[IDMVehicle]) -> float:
        base.road.vehicles = [vehicle, *main_road]  # alone on the ramp, so neither sees the other
        vehicle.act()
        return vehicle.action["acceleration"]

    free, stock_free = acceleration(ramp, []), acceleration(stock, [])
    slow = [place(base, layout.merge_start + 5.0, lane, speed=2.0) for lane in range(layout.lanes_count)]
    assert acceleration(ramp, slow) == pytest.approx(free), "the ramp vehicle reacted to main-road traffic"
    assert acceleration(stock, slow) < stock_free - 1.0, "a stock IDM vehicle there does see them (test is live)"

    # On the acceleration lane it sees the main road: MOBIL refuses to merge beside a car, merges otherwise.
    accel = ("b", "c", layout.lanes_count)
    alongside = slow
    for keep_car in (True, False):
        base.road.vehicles = [ramp] + (alongside if keep_car else [])
        ramp.position[:] = base.road.network.get_lane(accel).position(5.0, 0.0)
        ramp.heading, ramp.speed = 0.0, 20.0
        ramp.on_state_update()
        ramp.target_lane_index = ramp.lane_index
        ramp.timer = 10.0  # MOBIL decides now
        assert not ramp.blind
        ramp.act()
        merged = ramp.target_lane_index[2] == layout.lanes_count - 1
        assert merged is (not keep_car)


def test_truncation_at_time_limit_is_success() -> None:
    env = sim_bridge.make("lane-change", duration=3)
    env.reset(seed=0)
    flags = []
    for _ in range(3):
        _, _, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
        flags.append((terminated, truncated, "success" in info))
    assert flags == [(False, False, False), (False, False, False), (False, True, True)]
    assert info["success"] and env.unwrapped.time == pytest.approx(3.0)


def test_crash_terminates_without_success() -> None:
    env = sim_bridge.make("lane-change")
    env.reset(seed=0)
    base = empty(env)
    ego = base.vehicle
    place(base, ego.position[0] + 12.0, ego.lane_index[2], speed=0.0)
    ego.speed = 25.0
    for _ in range(5):
        _, reward, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
        if terminated:
            break
    assert terminated and not truncated and info["collision"] and not info["success"]
    assert info["collision_cost"] == pytest.approx(1.0) and reward < 0


def test_merging_fails_when_it_never_merges_and_merge_scenarios_succeed_at_the_time_limit() -> None:
    env = sim_bridge.make("merging")
    env.reset(seed=0)
    empty(env)
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["failure"] and not info["success"] and not info["collision"]
    assert info["collision_cost"] == env.unwrapped.config["reward"]["alpha4"] and reward < 0, "failure is charged"

    env = sim_bridge.make("merging")
    env.reset(seed=0)
    base = empty(env)
    steps = 0
    while True:  # lane left as soon as the acceleration lane allows it
        _, _, terminated, truncated, info = env.step(0)
        steps += 1
        if terminated or truncated:
            break
    # Fixed-length episodes: success is judged at the time limit (merged, and past the merge area by then).
    assert truncated and not terminated and info["success"], info
    assert steps == base.config["duration"] and base.vehicle.position[0] >= base.layout.success_x

    env = sim_bridge.make("yielding")
    env.reset(seed=0)
    base = empty(env)
    base.ramp_vehicle.position[1] += 100.0  # out of the way
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and info["success"] and steps == base.config["duration"]

    env = sim_bridge.make("yielding", duration=5)  # too short to get past the merge area: no success
    env.reset(seed=0)
    empty(env).ramp_vehicle.position[1] += 100.0
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(sim_bridge.SAFE_ACTION)
    assert truncated and not info["success"] and not info["collision"]


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_episode(name: str) -> None:
    def rollout(seed: int) -> tuple[np.ndarray, list[float]]:
        env = sim_bridge.make(name)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        observations, rewards = [obs], []
        for _ in range(8):
            obs, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            observations.append(obs)
            rewards.append(reward)
            if terminated or truncated:
                break
        return np.stack(observations), rewards

    a, b, c = rollout(7), rollout(7), rollout(8)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])


def test_config_routes() -> None:
    bands = [[28.0, 30.0], [22.0, 24.0], [16.0, 18.0]]
    env = gym.make("agrl/LaneChange-v1", config={"lanes_count": 3, "lane_speeds": bands, "reward": {"alpha1": 0.3}})
    cfg = env.unwrapped.config
    assert cfg["lanes_count"] == 3 and cfg["reward"]["alpha1"] == 0.3 and cfg["reward"]["alpha5"] == 0.2
    stock = sim_bridge.make("lane-change", road_engine="stock")
    stock.reset(seed=0)
    assert type(stock.unwrapped.road) is Road
    assert sim_bridge.make("merging", simulation_frequency=10).unwrapped.config["simulation_frequency"] == 10
    with pytest.raises(ValueError):
        sim_bridge.make("lane-change", road_engine="warp").reset(seed=0)
    with pytest.raises(ValueError):
        sim_bridge.make("parking")
