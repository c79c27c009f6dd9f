"""The fast engine gives stock highway-env's results: whole episodes, neighbour queries, collisions, lane lookup.

Everything runs real highway-env. The episode tests run every scenario with both engines (FastRoad and the
float-arithmetic vehicles of sim_bridge.fast_vehicles, against Road and highway-env's IDMVehicle) from the same
seed and random actions, and compare every vehicle's state and every reward at every decision.
"""

from __future__ import annotations

import argparse
import copy
import json

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Landmark, Obstacle

import sim_bridge
from sim_bridge import roads
from sim_bridge.fast_road import FastRoad, FastRoadNetwork
from sim_bridge.fast_vehicles import FastEgoVehicle, FastIDMVehicle
from sim_bridge.vector import make_vector_env
from sim_bridge.vehicles import EgoVehicle

EPISODES = 20
DECISIONS = 4  # per episode: short, so that 20 episodes of each scenario stay quick


def _state(env: gym.Env) -> np.ndarray:
    vehicles = env.unwrapped.road.vehicles
    return np.array([[*v.position, v.speed, v.heading, float(v.crashed)] for v in vehicles]).reshape(-1, 5)


def _trace(make_env, seed: int, decisions: int) -> list[tuple]:
    """(observation, reward, terminated, truncated, vehicle states, lane indexes) per decision."""
    env = make_env()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [(obs, 0.0, False, False, _state(env), [v.lane_index for v in env.unwrapped.road.vehicles])]
    for _ in range(decisions):
        obs, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        trace.append(
            (obs, reward, terminated, truncated, _state(env), [v.lane_index for v in env.unwrapped.road.vehicles])
        )
        if terminated or truncated:
            break
    env.close()
    return trace


def _assert_same(stock: list[tuple], fast: list[tuple]) -> None:
    assert len(stock) == len(fast)
    for step, (a, b) in enumerate(zip(stock, fast, strict=True)):
        np.testing.assert_allclose(b[0], a[0], rtol=1e-9, atol=1e-9, err_msg=f"observation, decision {step}")
        assert b[1] == pytest.approx(a[1], rel=1e-9, abs=1e-12), f"reward, decision {step}"
        assert b[2:4] == a[2:4], f"terminated/truncated, decision {step}"
        assert b[4].shape == a[4].shape, f"vehicle count, decision {step}"
        np.testing.assert_allclose(b[4], a[4], rtol=1e-9, atol=1e-9, err_msg=f"vehicle states, decision {step}")
        assert b[5] == a[5], f"lane indexes, decision {step}"


@pytest.mark.parametrize("scenario", sorted(sim_bridge.SCENARIOS))
def test_scenario_episodes_match_stock(scenario: str) -> None:
    moved = 0.0
    for seed in range(EPISODES):
        stock = _trace(lambda: sim_bridge.make(scenario, road_engine="stock"), seed, DECISIONS)
        fast = _trace(lambda: sim_bridge.make(scenario, road_engine="fast"), seed, DECISIONS)
        _assert_same(stock, fast)
        moved += abs(stock[-1][4][0, 0] - stock[0][4][0, 0])
    assert moved > EPISODES * 10.0  # the comparison covered real driving, not frozen scenes


def test_engines_use_their_vehicle_classes() -> None:
    fast, stock = sim_bridge.make("yielding", road_engine="fast"), sim_bridge.make("yielding", road_engine="stock")
    fast.reset(seed=0)
    stock.reset(seed=0)
    assert type(fast.unwrapped.vehicle) is FastEgoVehicle and type(stock.unwrapped.vehicle) is EgoVehicle
    assert FastIDMVehicle in {type(v) for v in fast.unwrapped.road.vehicles}
    assert {type(v) for v in stock.unwrapped.road.vehicles}.isdisjoint({FastIDMVehicle, FastEgoVehicle})


def _exact_trace(make_env, seed: int, decisions: int, actions) -> list[tuple]:
    """Bytes of the observation and of every vehicle's state, reward, flags, lane and target lane per decision."""
    env = make_env()

    def snapshot(obs: np.ndarray, *outcome) -> tuple:
        lanes = [(v.lane_index, v.target_lane_index) for v in env.unwrapped.road.vehicles]
        return obs.tobytes(), _state(env).tobytes(), lanes, outcome

    trace = [snapshot(env.reset(seed=seed)[0])]
    for step in range(decisions):
        obs, reward, terminated, truncated, _ = env.step(actions(step))
        trace.append(snapshot(obs, reward, terminated, truncated))
        if terminated or truncated:
            break
    env.close()
    return trace


@pytest.mark.slow  # dense traffic on both engines: not in scripts/test --quick
@pytest.mark.parametrize(("vehicles", "seeds", "decisions"), [(50, 2, 40), (100, 1, 20)])
def test_bench_traffic_is_bit_identical(vehicles: int, seeds: int, decisions: int) -> None:
    """The benchmark's lane change at 50 and 100 vehicles, long episodes (MOBIL lane changes): same bits."""
    from agrl_ros.benchmarks.sim import lane_change_traffic

    config = lane_change_traffic(vehicles)
    for seed in range(seeds):
        actions = [1] * decisions  # keep lane (random lane changes crash the ego in a few decisions), one change
        actions[decisions // 2] = 2 * seed
        stock = _exact_trace(
            lambda: sim_bridge.make("lane-change", road_engine="stock", **config), seed, decisions, actions.__getitem__
        )
        fast = _exact_trace(
            lambda: sim_bridge.make("lane-change", road_engine="fast", **config), seed, decisions, actions.__getitem__
        )
        assert len(stock) > decisions // 2
        assert fast == stock


def test_dense_colliding_traffic_matches_stock() -> None:
    """Traffic that collides with traffic, packed tight: exercises crashes, impacts and many lane changes."""
    config = {
        "vehicles_count": 60,
        "traffic_collisions": True,
        "spacing_mean": 14.0,
        "spacing_min": 9.0,
        "traffic_speed": [15.0, 30.0],
    }
    crashes = 0
    for seed in range(3):
        stock = _trace(lambda: sim_bridge.make("lane-change", road_engine="stock", **config), seed, 8)
        fast = _trace(lambda: sim_bridge.make("lane-change", road_engine="fast", **config), seed, 8)
        _assert_same(stock, fast)
        crashes += int(stock[-1][4][:, 4].sum())
    assert crashes > 0


def test_highway_v0_with_fast_road_matches_stock() -> None:
    """Per-segment neighbour search (connected lanes off) and all-collidable traffic of stock highway-v0."""
    config = {"vehicles_count": 30, "simulation_frequency": 5, "duration": 10}

    def make(fast: bool):
        env = gym.make("highway-v0", config=config)
        if fast:  # highway-v0 builds a plain Road at each reset; switch it after the reset
            reset = env.unwrapped.reset

            def reset_fast(**kwargs):
                out = reset(**kwargs)
                env.unwrapped.road.__class__ = FastRoad
                return out

            env.unwrapped.reset = reset_fast
        return env

    for seed in range(2):
        _assert_same(_trace(lambda: make(False), seed, 4), _trace(lambda: make(True), seed, 4))


def _scene(connected: bool, seed: int) -> FastRoad:
    """Dense traffic on the merge network (segments, ramp, lane end), an obstacle and a landmark."""
    layout = roads.merge(2, 120.0, 60.0, 60.0, 80.0)
    road = FastRoad(
        network=layout.network, np_random=np.random.default_rng(seed), neighbour_vehicles_connected_lanes=connected
    )
    rng = np.random.default_rng(seed)
    for _ in range(40):
        lane_index = list(road.network.lanes_dict())[rng.integers(len(road.network.lanes_dict()))]
        lane = road.network.get_lane(lane_index)
        s = float(rng.uniform(-7, lane.length + 7))  # also just past either end (on_lane: 5 m)
        vehicle = IDMVehicle(
            road,
            lane.position(s, float(rng.uniform(-2.5, 2.5))),
            lane.heading_at(s) + float(rng.normal(0, 0.1)),
            speed=float(rng.uniform(0, 30)),
        )
        road.vehicles.append(vehicle)
    # Exact ties of longitudinal position (same s, other lane / same spot): stock's loop order decides them.
    road.vehicles.append(IDMVehicle(road, road.vehicles[0].position.copy(), road.vehicles[0].heading, 10.0))
    road.objects.append(Obstacle(road, layout.network.get_lane(("b", "c", 2)).position(30.0, 0)))
    road.objects.append(Landmark(road, layout.network.get_lane(("a", "b", 1)).position(50.0, 0)))
    return road


@pytest.mark.parametrize("connected", [False, True])
def test_neighbour_vehicles_match_stock_on_every_lane(connected: bool) -> None:
    for seed in range(3):
        road = _scene(connected, seed)
        lane_indexes = list(road.network.lanes_dict())
        found = 0
        with road.indexed():
            for vehicle in road.vehicles:
                for lane_index in [None, *lane_indexes]:
                    expected = Road.neighbour_vehicles(road, vehicle, lane_index)
                    assert road.neighbour_vehicles(vehicle, lane_index) == expected, (vehicle, lane_index)
                    found += sum(v is not None for v in expected)
        assert found > 100


def test_collisions_match_stock() -> None:
    """Overlapping and nearly touching vehicles, an obstacle and a landmark: same crashed, impact and hit."""
    for seed in range(5):
        fast = _scene(True, seed)
        rng = np.random.default_rng(seed)
        for v in fast.vehicles[::3]:  # put some vehicles onto others
            other = fast.vehicles[int(rng.integers(len(fast.vehicles)))]
            v.position = other.position + rng.normal(0, 2.0, 2)
        fast.objects[-1].position = fast.vehicles[1].position.copy()
        stock = copy.deepcopy(fast)
        stock.__class__ = Road
        dt = 0.2
        fast.act()
        stock.act()
        fast.step(dt)
        stock.step(dt)
        assert sum(v.crashed for v in stock.vehicles) > 0
        for a, b in zip(stock.vehicles + stock.objects, fast.vehicles + fast.objects, strict=True):
            assert (a.crashed, a.hit) == (b.crashed, b.hit)
            np.testing.assert_array_equal(np.asarray(b.impact, float), np.asarray(a.impact, float))
            np.testing.assert_array_equal(b.position, a.position)


def test_closest_lane_matches_stock_including_ties() -> None:
    stock = roads.merge(3, 100.0, 50.0, 50.0, 50.0).network
    fast = FastRoadNetwork()
    fast.graph = stock.graph
    rng = np.random.default_rng(0)
    points = [(rng.uniform(-20, 300), rng.uniform(-6, 20), rng.choice([None, rng.normal(0, 0.5)])) for _ in range(2000)]
    points += [(x, y, h) for x in (0.0, 50.0, 100.0, 150.0) for y in (2.0, 6.0, 10.0) for h in (None, 0.0)]  # ties
    for x, y, heading in points:
        position = np.array([x, y])
        assert fast.get_closest_lane_index(position, heading) == stock.get_closest_lane_index(position, heading)
    straight = RoadNetwork.straight_road_network(4)
    assert isinstance(straight.get_lane(("0", "1", 0)), StraightLane)


def test_batched_closest_lane_matches_stock_including_ties() -> None:
    """FastRoad.step's array lane lookup (all lanes straight and axis-aligned) against stock, row by row."""
    stock = RoadNetwork.straight_road_network(4, length=500.0)
    fast = FastRoadNetwork()
    fast.graph = stock.graph
    rng = np.random.default_rng(1)
    xs = np.concatenate([rng.uniform(-50, 600, 1500), np.repeat([0.0, 250.0, 500.0], 8)])
    ys = np.concatenate([rng.uniform(-6, 18, 1500), np.tile([2.0, 6.0, 10.0, 0.0, 4.0, 8.0, 12.0, -2.0], 3)])
    headings = np.concatenate([rng.normal(0, 0.5, 1500), np.zeros(24)])  # the fixed rows sit on lane borders
    positions = np.stack([xs, ys], axis=1)
    batched = fast.closest_lane_indices(positions, headings)
    assert batched == [stock.get_closest_lane_index(p, h) for p, h in zip(positions, headings, strict=True)]
    assert fast.closest_lane_indices(np.array([[np.nan, 0.0]]), np.zeros(1)) is None  # non-finite: per position
    merge = FastRoadNetwork()
    merge.graph = roads.merge(3, 100.0, 50.0, 50.0, 50.0).network.graph
    assert merge.closest_lane_indices(positions[:3], headings[:3]) is None  # a sine lane: per position


def test_vector_env_is_seeded_and_steps() -> None:
    obs = []
    for _ in range(2):
        envs = make_vector_env("lane-change", 2, seed=7)
        first, _ = envs.reset()
        stepped, rewards, *_ = envs.step(np.array([1, 1]))
        envs.close()
        assert first.shape == (2, 36) and stepped.shape == (2, 36) and rewards.shape == (2,)
        obs.append(stepped)
    np.testing.assert_array_equal(obs[0], obs[1])
    assert not np.array_equal(obs[0][0], obs[0][1])  # the two workers got different seeds
    single = make_vector_env("yielding", 1, seed=0)
    assert single.reset()[0].shape == (1, 42)
    single.close()


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_two_worker_vector_env_equals_sync(mode: str) -> None:
    """InlineFirstVectorEnv (env 0 in-process, env 1 in a worker) against SyncVectorEnv on the same envs:
    observations, rewards, flags and infos at every step, through episode ends and autoresets."""
    from functools import partial

    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from sim_bridge.vector import InlineFirstVectorEnv, make_env

    mode = AutoresetMode(mode)
    fns = [partial(make_env, "merging", 3 + i, road_engine="fast") for i in range(2)]
    mixed, sync = InlineFirstVectorEnv(fns, autoreset_mode=mode), SyncVectorEnv(fns, autoreset_mode=mode)
    try:
        for a, b in zip(mixed.reset(), sync.reset(), strict=True):
            _assert_same_tree(a, b)
        rng, ends = np.random.default_rng(0), 0
        for _ in range(40):
            actions = rng.integers(0, 5, size=2)
            stepped, expected = mixed.step(actions), sync.step(actions)
            for a, b in zip(stepped, expected, strict=True):
                _assert_same_tree(a, b)
            ends += int((expected[2] | expected[3]).sum())
        assert ends > 0  # random merging actions end episodes: autoreset was covered
    finally:
        mixed.close()
        sync.close()


def test_vector_env_after_an_error_gives_each_env_its_own_next_answer() -> None:
    """Env 0 fails a step (not an action) while env 1, in its worker, takes it: the worker's reply is taken
    anyway, so the next step returns each env's next state, not a stale one."""
    from functools import partial

    from sim_bridge.vector import InlineFirstVectorEnv, make_env

    fns = [partial(make_env, "merging", 3 + i, road_engine="fast") for i in range(2)]
    mixed, alone = InlineFirstVectorEnv(fns), [fn() for fn in fns]
    try:
        mixed.reset()
        for env in alone:
            env.reset()
        with pytest.raises(ValueError, match="outside"):
            mixed.step(np.array([99, 1]))
        stepped = mixed.step(np.array([1, 1]))[0]
        np.testing.assert_array_equal(stepped[0], alone[0].step(1)[0])  # env 0 never took the bad step
        alone[1].step(1)
        np.testing.assert_array_equal(stepped[1], alone[1].step(1)[0])  # env 1 took both
    finally:
        mixed.close()
        for env in alone:
            env.close()


def _assert_same_tree(a, b) -> None:
    if isinstance(b, dict):
        assert list(a) == list(b) or set(a) == set(b)
        for key in b:
            _assert_same_tree(a[key], b[key])
    elif isinstance(b, np.ndarray) and b.dtype == object:  # e.g. same-step final observations, per env
        assert isinstance(a, np.ndarray) and a.shape == b.shape
        for x, y in zip(a.tolist(), b.tolist(), strict=True):
            _assert_same_tree(x, y)
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # runs the benchmark command's figures: not in scripts/test --quick
def test_bench_sim_json(capsys: pytest.CaptureFixture[str]) -> None:
    from agrl_ros.benchmarks import sim

    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    args = parser.parse_args(["--json", "--decisions", "1", "--repeats", "1", "--vehicles", "50", "--workers", "1"])
    assert sim.main(args) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("lane-change", "yielding", "merging", "stock_highway_v0", "fast_vs_stock_50"):
        assert result[key] > 0
    assert set(result["vector"]) == set(result["parallel"]) == {"1"}
    assert result["vector"]["1"] > 0 and result["parallel"]["1"] > 0
