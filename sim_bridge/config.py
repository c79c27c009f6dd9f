"""Default configuration of the three scenarios, and the one place a road is built.

Every key can be overridden through ``gymnasium.make(id, config={...})`` or ``sim_bridge.make(name, **overrides)``;
nested dicts (``observation``, ``reward``) are merged key by key. docs/scenarios.md explains each choice.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from msg_spec.driving import LANES  # the observation ranges' and the lane counts' home (no highway-env there)
from msg_spec.observation import OBSERVATION

# Reward weights of eq. 27-32 (lane-change values; the merge scenarios override a few below). One step's speed
# term is in [0, alpha1]; alpha1 is sized to each scenario's episode length so that a competent driver (the
# rule-based expert of sim_bridge.reference) returns a little above Table 3's R_th (24 / 9.0 / 7.5, ~90 % of the
# paper's converged return) and lane keeping well below it. See docs/scenarios.md.
REWARD: dict[str, float] = {
    "alpha1": 0.15,  # speed reward weight (eq. 28): 200 steps -> at most 30
    "alpha2": 0.01,  # |acceleration| weight [per m/s2] (eq. 29)
    "alpha3": 0.05,  # lane-change weight (eq. 29)
    "alpha4": 1.0,  # collision penalty (eq. 31 uses 1), also charged on task failure
    "alpha5": 0.2,  # safe-distance weight (eq. 30)
    "alpha6": 0.1,  # merge-speed weight (eq. 32), yielding only
    "v_min": 15.0,  # [m/s] desired speed interval of eq. 28: the slowest lane's speed ...
    "v_max": 27.0,  # ... to what IDM reaches in the fastest lane
}

_COMMON: dict[str, Any] = {
    "simulation_frequency": 5,  # [Hz] 5 sub-steps per decision; highway-env's own "fast" variants use 5
    "policy_frequency": 1,  # [Hz] one decision per second (paper §4.1)
    "road_engine": "fast",  # "stock" highway-env Road, "fast" sim_bridge.fast_road.FastRoad, "jit" sim_bridge.jit_env
    "neighbour_vehicles_connected_lanes": True,  # see across segment joints, or IDM cars rear-end at joints
    "traffic_speed": [20.0, 25.0],  # [m/s] initial and desired speed of other vehicles when lane_speeds is None
    "lane_speeds": None,  # [[lo, hi] m/s per main lane, left to right]: each lane's band of desired speeds
    "traffic_politeness": 0.5,  # MOBIL politeness p of the traffic (highway-env 0): slow cars stay out of fast lanes
    "spacing_min": 15.0,  # [m] smallest initial gap (centre to centre) between two vehicles in a lane
    "traffic_window": [110.0, 160.0],  # [m] traffic is kept only this far behind/ahead of the ego
    "vehicles_count": 60,  # upper bound of other vehicles alive at once
    "traffic_collisions": False,  # also collide traffic with traffic (ego and ramp vehicle always collide)
    "ego_target_speeds": [10.0, 30.0],  # [m/s] range that accelerate/decelerate move the ego's target speed in
    "ego_speed_step": 5.0,  # [m/s] change of target speed per accelerate/decelerate
    "observation": OBSERVATION,
    "reward": REWARD,
    # highway-env viewer
    "screen_width": 900,
    "screen_height": 200,
    "centering_position": [0.4, 0.5],
    "scaling": 4.0,
    "show_trajectories": False,
    "offscreen_rendering": None,  # None: from render_mode (highway-env's rule)
    "real_time_rendering": False,
    "render_agent": True,
    "manual_control": False,
}

SCENARIO_DEFAULTS: dict[str, dict[str, Any]] = {
    "lane-change": {
        "lanes_count": LANES["lane-change"],
        "duration": 200,  # [s] = 200 decisions (paper §4.1)
        # Lanes differ in speed, so that choosing a lane pays; IDM with these gaps settles 3-5 m/s below the band.
        "lane_speeds": [[30.0, 34.0], [25.0, 29.0], [20.0, 24.0], [15.0, 19.0]],
        "spacing_mean": 60.0,  # [m] per lane; the paper's 30 m spacing would hold IDM traffic under 18 m/s
        "spacing_min": 40.0,
        "ego_longitudinal": "idm",  # 3 lateral actions, IDM follows traffic
        "ego_speed": 25.0,
        "ego_target_speed": 30.0,
    },
    "yielding": {
        "lanes_count": LANES["yielding"],
        "before_length": 200.0,  # [m] main road before the ramp joins
        "ramp_length": 80.0,
        "merge_length": 80.0,  # acceleration lane
        "after_length": 150.0,
        "duration": 80,  # [s] fixed (see docs/scenarios.md); the ego passes the merge area in ~15 s
        "lane_speeds": [[30.0, 34.0], [24.0, 28.0]],
        "spacing_mean": 80.0,  # [m] per lane: the paper's 40 m between consecutive vehicles on 2 lanes
        "spacing_min": 40.0,
        "ego_longitudinal": "idm",
        "ego_speed": 25.0,
        "ego_target_speed": 25.0,
        "ramp_speed": [18.0, 22.0],  # [m/s] initial speed of the ramp vehicle
        "ramp_target_speed": 30.0,
        "ramp_max_braking_imposed": 4.0,  # [m/s2] gap acceptance of the ramp vehicle (stock MOBIL 2): it merges boldly
        "conflict_offset": [-20.0, 20.0],  # [m] ego start relative to where it meets the ramp vehicle
        "reward": {"alpha1": 0.3, "alpha5": 0.5, "alpha6": 0.3, "v_min": 15.0, "v_max": 30.0},
    },
    "merging": {
        "lanes_count": LANES["merging"],
        "before_length": 200.0,
        "ramp_length": 80.0,
        "merge_length": 150.0,
        "after_length": 150.0,
        "duration": 50,  # [s] fixed (see docs/scenarios.md); a good merge is done in ~10 s
        "lane_speeds": [[30.0, 34.0], [24.0, 28.0]],
        "spacing_mean": 50.0,  # [m] per lane: the paper's 25 m between consecutive vehicles on 2 lanes
        "spacing_min": 30.0,
        "ego_longitudinal": "idm",
        "ego_speed": 20.0,
        "ego_target_speed": 20.0,
        "reward": {"alpha1": 0.5, "alpha5": 0.4, "v_min": 15.0, "v_max": 30.0},
    },
}


ENGINES = ("fast", "stock", "jit")


def default_config(scenario: str) -> dict[str, Any]:
    """Full default config of one scenario (a fresh deep copy)."""
    return merge_config(copy.deepcopy(_COMMON), copy.deepcopy(SCENARIO_DEFAULTS[scenario]))


def merge_config(base: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Override ``base`` in place; dict values (observation, reward) are merged key by key."""
    for key, value in (overrides or {}).items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    return base


def make_road(
    network: RoadNetwork,
    np_random: np.random.Generator,
    record_history: bool = False,
    engine: str = "stock",
    neighbour_vehicles_connected_lanes: bool = True,
) -> Road:
    """Every scenario's road comes from here, so the engine switch is in one place. ``"jit"`` builds the scene
    on a stock road, which sim_bridge.jit_env then takes over."""
    if engine == "fast":
        from sim_bridge.fast_road import FastRoad  # lazy: the stock path must not need it

        road_class: type[Road] = FastRoad
    elif engine in ("stock", "jit"):
        road_class = Road
    else:
        raise ValueError(f"road_engine must be one of {ENGINES}, not {engine!r}")
    return road_class(
        network=network,
        np_random=np_random,
        record_history=record_history,
        neighbour_vehicles_connected_lanes=neighbour_vehicles_connected_lanes,
    )


def traffic_vehicle_class(engine: str = "stock") -> type[IDMVehicle]:
    """The IDM/MOBIL class of the traffic: highway-env's, or (``"fast"``) its float-arithmetic twin."""
    if engine == "fast":
        from sim_bridge.fast_vehicles import FastIDMVehicle  # lazy: the stock path must not need it

        return FastIDMVehicle
    if engine in ("stock", "jit"):
        return IDMVehicle
    raise ValueError(f"road_engine must be one of {ENGINES}, not {engine!r}")
