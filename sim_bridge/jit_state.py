"""Struct-of-arrays state of the jit engine (``road_engine: "jit"``), and its import from / export to a road.

K environments of one scenario share one set of arrays, one row per environment:

- ``f[K, NF, C]`` / ``iv[K, NI, C]``: one float / int field per row, one column per entity. Entities are kept in
  stock's iteration order: the road's vehicles (``0 .. n_veh``, the ego first) then its objects (``n_veh ..
  n_veh + n_obj``), so every "first of equal" rule of highway-env (neighbours, lane lookup, impacts) is the same;
- ``env_f[K, NE_F]`` / ``env_i[K, NE_I]``: the episode's clock and counts;
- the road network as lane tables (``Tables``), identical for every environment of a scenario. A lane is an int:
  its rank in the network's graph order (the order of ``RoadNetwork.get_closest_lane_index``).

Field values are those of highway-env's objects (``Vehicle.position``, ``heading``, ``speed``, ``lane_index``,
``target_lane_index``, ``timer``, ``target_speed``, ``impact``, ``action``, ``crashed``, ...): ``import_road``
reads a stock or fast road into row ``k``, ``export_road`` writes row ``k`` back into a road's objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.road.lane import SineLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle, RoadObject

from sim_bridge.roads import Layout
from sim_bridge.vehicles import EgoVehicle, RampVehicle

# Entity float fields (rows of f[k]).
X, Y, HEADING, SPEED, TIMER, TARGET_SPEED, IMPACT_X, IMPACT_Y, ACC, STEER = range(10)
POLITENESS, MAX_BRAKING, LENGTH, WIDTH, DIAGONAL = range(10, 15)
NF = 15
# Entity int fields (rows of iv[k]).
LANE, TARGET_LANE, KIND, CRASHED, HAS_IMPACT, CHECK_COLLISIONS, COLLIDABLE, LANE_CHANGE, UID = range(9)
NI = 9
# Entity kinds: highway-env's IDMVehicle (the traffic), the scenarios' EgoVehicle and RampVehicle, an Obstacle.
TRAFFIC, EGO, RAMP, OBSTACLE = range(4)
# Episode fields.
E_TIME, E_RAMP_SPEED = range(2)
NE_F = 2
N_VEH, N_OBJ, NEXT_UID, FAILED, STEPS = range(5)
NE_I = 5

# Lane table columns: lanes_f[L, ...] and lanes_i[L, ...].
L_SX, L_SY, L_DX, L_DY, L_LX, L_LY, L_LENGTH, L_HEADING, L_WIDTH, L_SPEED_LIMIT, L_AMP, L_PULSE, L_PHASE = range(13)
NLF = 13
L_SINE, L_FORBIDDEN, L_ROAD, L_ID, L_COLUMN, L_RAMP, L_BLIND = range(7)
NLI = 7

# Scenario parameters (params[...]).
(
    P_DT,
    P_FRAMES,
    P_PERIOD,
    P_DURATION,
    P_LANES,
    P_MAIN_LANES,
    P_TS_MIN,
    P_TS_MAX,
    P_TS_STEP,
    P_EGO_IDM,
    P_BEHIND,
    P_AHEAD,
    P_SPACING_MEAN,
    P_SPACING_MIN,
    P_MAX_COUNT,
    P_TRAFFIC_COLLISIONS,
    P_TRAFFIC_POLITENESS,
    P_X_START,
    P_X_END,
    P_MERGE_START,
    P_MERGE_END,
    P_SUCCESS_X,
    P_SCENARIO,
    P_WITH_RAMP,
    P_MAIN_COLUMNS,
    P_N_SLOTS,
    P_A1,
    P_A2,
    P_A3,
    P_A4,
    P_A5,
    P_A6,
    P_V_MIN,
    P_V_MAX,
    P_PERCEPTION,
    P_X_RANGE,
    P_Y_RANGE,
    P_BOUNDARY_RANGE,
    P_EGO_SPEED_RANGE,
    P_SPEED_RANGE,
    P_VY_RANGE,
    P_ACC_RANGE,
    P_LANE_WIDTH,
) = range(43)
NP_ = 43
SCENARIO_CODES = {"lane-change": 0, "yielding": 1, "merging": 2}

# Step outputs: info[k, ...].
(
    I_SPEED,
    I_ACCELERATION,
    I_SPEED_REWARD,
    I_COMFORT,
    I_SAFETY,
    I_COLLISION_COST,
    I_MERGE_COST,
    I_COLLISION,
    I_LANE_CHANGE,
    I_TIME,
    I_SUCCESS,
    I_FAILURE,
    I_TERMINATED,
    I_TRUNCATED,
) = range(14)
NINFO = 14
INFO_FLOATS = (
    ("speed", I_SPEED),
    ("acceleration", I_ACCELERATION),
    ("speed_reward", I_SPEED_REWARD),
    ("comfort_cost", I_COMFORT),
    ("safety_cost", I_SAFETY),
    ("collision_cost", I_COLLISION_COST),
    ("merge_cost", I_MERGE_COST),
)


@dataclass
class Tables:
    """A road network as arrays (see the module doc); ``indexes[L]`` is lane L's highway-env index."""

    lanes_f: np.ndarray
    lanes_i: np.ndarray
    nb_lane: np.ndarray  # [L, M]: the lanes Road.neighbour_vehicles searches for lane L, in stock's order ...
    nb_off: np.ndarray  # ... with the offsets into L's longitudinal frame
    nb_n: np.ndarray
    road_lanes: np.ndarray  # [R, n]: lanes of road R (a (from, to) pair) by id
    road_n: np.ndarray
    road_next: np.ndarray  # [R, m]: roads starting at R's end (graph[_to] order); road_next_n[R] = -1: none
    road_next_n: np.ndarray
    indexes: list[LaneIndex]

    def as_tuple(self) -> tuple[np.ndarray, ...]:
        return (
            self.lanes_f,
            self.lanes_i,
            self.nb_lane,
            self.nb_off,
            self.nb_n,
            self.road_lanes,
            self.road_n,
            self.road_next,
            self.road_next_n,
        )


def build_tables(network: RoadNetwork, layout: Layout, connected_lanes: bool = True) -> Tables:
    """Lane tables of ``network``; straight and sine lanes only (every lane of the scenarios)."""
    indexes, lanes = [], []
    for _from, to_dict in network.graph.items():
        for _to, road_lanes in to_dict.items():
            for _id, lane in enumerate(road_lanes):
                indexes.append((_from, _to, _id))
                lanes.append(lane)
    rank = {index: k for k, index in enumerate(indexes)}
    roads = list(dict.fromkeys(index[:2] for index in indexes))
    road_rank = {road: k for k, road in enumerate(roads)}
    lanes_f = np.zeros((len(lanes), NLF))
    lanes_i = np.zeros((len(lanes), NLI), dtype=np.int64)
    for k, (index, lane) in enumerate(zip(indexes, lanes, strict=True)):
        if type(lane) not in (StraightLane, SineLane):
            raise ValueError(f"the jit engine knows straight and sine lanes, not {type(lane).__name__}")
        sine = type(lane) is SineLane
        limit = np.nan if lane.speed_limit is None else float(lane.speed_limit)
        lanes_f[k] = (
            *lane.start,
            *lane.direction,
            *lane.direction_lateral,
            lane.length,
            lane.heading,
            lane.width,
            limit,
            lane.amplitude if sine else 0.0,
            lane.pulsation if sine else 0.0,
            lane.phase if sine else 0.0,
        )
        lanes_i[k] = (
            int(sine),
            int(bool(lane.forbidden)),
            road_rank[index[:2]],
            index[2],
            layout.columns.get(index, -1),
            int(index in layout.ramp_lanes),
            int(index[:2] in layout.blind_roads),
        )
    # Road.neighbour_vehicles' lanes_offsets, in its order.
    offsets: list[list[tuple[int, float]]] = []
    for index, lane in zip(indexes, lanes, strict=True):
        row = [(rank[index], 0.0)]
        if connected_lanes:
            _from, _to, _id = index
            for _next, next_lanes in network.graph.get(_to, {}).items():
                if _id < len(next_lanes):
                    row.append((rank[(_to, _next, _id)], float(lane.length)))
                elif next_lanes:
                    row.append((rank[(_to, _next, 0)], float(lane.length)))
            for _prev, to_dict in network.graph.items():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    pid = _id if _id < len(prev_lanes) else 0
                    if prev_lanes:
                        row.append((rank[(_prev, _from, pid)], -float(prev_lanes[pid].length)))
        offsets.append(row)
    width = max(len(r) for r in offsets)
    nb_lane = np.full((len(lanes), width), -1, dtype=np.int64)
    nb_off = np.zeros((len(lanes), width))
    for k, row in enumerate(offsets):
        for m, (lane_k, off) in enumerate(row):
            nb_lane[k, m], nb_off[k, m] = lane_k, off
    nb_n = np.array([len(r) for r in offsets], dtype=np.int64)
    n_max = max(len(network.graph[a][b]) for a, b in roads)
    road_lanes = np.full((len(roads), n_max), -1, dtype=np.int64)
    road_n = np.zeros(len(roads), dtype=np.int64)
    nexts = [list(network.graph[b].keys()) if b in network.graph else None for _, b in roads]
    road_next = np.full((len(roads), max([len(n) for n in nexts if n] or [1])), -1, dtype=np.int64)
    road_next_n = np.full(len(roads), -1, dtype=np.int64)
    for r, (a, b) in enumerate(roads):
        road_n[r] = len(network.graph[a][b])
        for i in range(road_n[r]):
            road_lanes[r, i] = rank[(a, b, i)]
        if nexts[r] is not None:
            road_next_n[r] = len(nexts[r])
            for m, c in enumerate(nexts[r]):
                road_next[r, m] = road_rank[(b, c)]
    return Tables(lanes_f, lanes_i, nb_lane, nb_off, nb_n, road_lanes, road_n, road_next, road_next_n, indexes)


def scenario_params(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """(params, bands [lanes, 2]) of a scenario env (an ``AgrlEnv`` after ``reset``)."""
    cfg, layout = env.config, env.layout
    reward, obs = cfg["reward"], cfg["observation"]
    p = np.zeros(NP_)
    p[P_DT] = 1.0 / cfg["simulation_frequency"]
    p[P_FRAMES] = int(cfg["simulation_frequency"] // cfg["policy_frequency"])
    p[P_PERIOD] = 1.0 / cfg["policy_frequency"]
    p[P_DURATION] = cfg["duration"]
    p[P_LANES] = layout.lanes_count
    p[P_MAIN_LANES] = env.vehicle.main_lanes
    p[P_TS_MIN], p[P_TS_MAX] = env.vehicle.target_speeds
    p[P_TS_STEP] = env.vehicle.speed_step
    p[P_EGO_IDM] = float(env.vehicle.longitudinal == "idm")
    p[P_BEHIND], p[P_AHEAD] = env.traffic.behind, env.traffic.ahead
    p[P_SPACING_MEAN], p[P_SPACING_MIN] = env.traffic.mean, env.traffic.min_gap
    p[P_MAX_COUNT] = env.traffic.max_count
    p[P_TRAFFIC_COLLISIONS] = float(env.traffic.collisions)
    p[P_TRAFFIC_POLITENESS] = env.traffic.politeness
    p[P_X_START], p[P_X_END] = layout.x_start, layout.x_end
    p[P_MERGE_START], p[P_MERGE_END], p[P_SUCCESS_X] = layout.merge_start, layout.merge_end, layout.success_x
    p[P_SCENARIO] = SCENARIO_CODES[env.scenario]
    p[P_WITH_RAMP] = float(env.with_ramp)
    p[P_MAIN_COLUMNS] = layout.lanes_count + int(env._ramp_in_main_slots())
    p[P_N_SLOTS] = env.n_slots
    for key, index in (("alpha1", P_A1), ("alpha2", P_A2), ("alpha3", P_A3), ("alpha4", P_A4), ("alpha5", P_A5)):
        p[index] = reward[key]
    p[P_A6], p[P_V_MIN], p[P_V_MAX] = reward["alpha6"], reward["v_min"], reward["v_max"]
    for key, index in (
        ("perception_range", P_PERCEPTION),
        ("x_range", P_X_RANGE),
        ("y_range", P_Y_RANGE),
        ("boundary_range", P_BOUNDARY_RANGE),
        ("ego_speed_range", P_EGO_SPEED_RANGE),
        ("speed_range", P_SPEED_RANGE),
        ("vy_range", P_VY_RANGE),
        ("acc_range", P_ACC_RANGE),
    ):
        p[index] = obs[key]
    p[P_LANE_WIDTH] = StraightLane.DEFAULT_WIDTH
    bands = np.array(env.traffic.bands, dtype=float).reshape(-1, 2)
    return p, bands


class Batch:
    """The arrays of K environments with room for ``capacity`` entities each."""

    def __init__(self, k: int, capacity: int, n_obs: int) -> None:
        self.capacity = capacity
        self.f = np.zeros((k, NF, capacity))
        self.iv = np.zeros((k, NI, capacity), dtype=np.int64)
        self.env_f = np.zeros((k, NE_F))
        self.env_i = np.zeros((k, NE_I), dtype=np.int64)
        self.obs = np.zeros((k, n_obs), dtype=np.float32)
        self.reward = np.zeros(k)
        self.info = np.zeros((k, NINFO))
        # Row k's entity uid -> highway-env object (for export; new vehicles get new uids).
        self.objects: list[dict[int, RoadObject]] = [{} for _ in range(k)]


def _kind(entity: RoadObject) -> int:
    if isinstance(entity, EgoVehicle):
        return EGO
    if isinstance(entity, RampVehicle):
        return RAMP
    if isinstance(entity, IDMVehicle):
        return TRAFFIC
    if type(entity) is Obstacle:
        return OBSTACLE
    raise ValueError(f"the jit engine cannot simulate a {type(entity).__name__}")


def import_road(batch: Batch, k: int, road: Road, tables: Tables, time: float = 0.0, steps: int = 0) -> None:
    """Row ``k`` := the full state of ``road`` (its vehicles, the ego first, then its objects)."""
    rank = {index: n for n, index in enumerate(tables.indexes)}
    entities = list(road.vehicles) + list(road.objects)
    if len(entities) > batch.capacity:
        raise ValueError(f"{len(entities)} entities exceed the jit engine's capacity {batch.capacity}")
    if not road.vehicles or not isinstance(road.vehicles[0], EgoVehicle):
        raise ValueError("the jit engine expects the ego as the road's first vehicle")
    f, iv = batch.f[k], batch.iv[k]
    f[:] = 0.0
    iv[:] = 0
    batch.objects[k] = {}
    for n, e in enumerate(entities):
        kind = _kind(e)
        if (kind == OBSTACLE) != (n >= len(road.vehicles)):
            raise ValueError("the jit engine expects vehicles in road.vehicles and obstacles in road.objects")
        vehicle = kind != OBSTACLE
        f[X, n], f[Y, n] = (float(c) for c in e.position)
        f[HEADING, n], f[SPEED, n] = float(e.heading), float(e.speed)
        f[LENGTH, n], f[WIDTH, n], f[DIAGONAL, n] = e.LENGTH, e.WIDTH, float(e.diagonal)
        iv[LANE, n] = rank[e.lane_index]
        iv[CRASHED, n] = int(bool(e.crashed))
        iv[CHECK_COLLISIONS, n] = int(bool(e.check_collisions))
        iv[COLLIDABLE, n] = int(bool(e.collidable))
        iv[KIND, n] = kind
        iv[UID, n] = n
        batch.objects[k][n] = e
        if not e.solid:
            raise ValueError("the jit engine has no non-solid objects")
        if vehicle:
            iv[TARGET_LANE, n] = rank[e.target_lane_index]
            f[TIMER, n] = float(e.timer)
            f[TARGET_SPEED, n] = float(e.target_speed)
            if e.impact is not None:
                iv[HAS_IMPACT, n] = 1
                f[IMPACT_X, n], f[IMPACT_Y, n] = (float(c) for c in e.impact)
            f[ACC, n], f[STEER, n] = float(e.action["acceleration"]), float(e.action["steering"])
            f[POLITENESS, n] = float(e.POLITENESS)
            f[MAX_BRAKING, n] = float(e.LANE_CHANGE_MAX_BRAKING_IMPOSED)
            iv[LANE_CHANGE, n] = int(bool(e.enable_lane_change))
            if e.route:
                raise ValueError("the jit engine has no routes")
    env_i = batch.env_i[k]
    env_i[N_VEH], env_i[N_OBJ], env_i[NEXT_UID] = len(road.vehicles), len(road.objects), len(entities)
    env_i[FAILED], env_i[STEPS] = 0, steps
    batch.env_f[k, E_TIME] = time


def export_road(batch: Batch, k: int, road: Road, tables: Tables) -> None:
    """Write row ``k`` into ``road``: known entities are updated in place, new vehicles are created (IDMVehicle)."""
    f, iv, env_i = batch.f[k], batch.iv[k], batch.env_i[k]
    known = batch.objects[k]
    vehicles, objects = [], []
    for n in range(int(env_i[N_VEH] + env_i[N_OBJ])):
        uid = int(iv[UID, n])
        e = known.get(uid)
        if e is None:
            e = IDMVehicle(road, np.array([f[X, n], f[Y, n]]), speed=float(f[SPEED, n]))
            known[uid] = e
        e.position = np.array([f[X, n], f[Y, n]])
        e.heading, e.speed = float(f[HEADING, n]), float(f[SPEED, n])
        e.lane_index = tables.indexes[iv[LANE, n]]
        e.lane = road.network.get_lane(e.lane_index)
        e.crashed = bool(iv[CRASHED, n])
        if iv[KIND, n] == OBSTACLE:
            objects.append(e)
            continue
        e.target_lane_index = tables.indexes[iv[TARGET_LANE, n]]
        e.timer, e.target_speed = float(f[TIMER, n]), float(f[TARGET_SPEED, n])
        e.impact = np.array([f[IMPACT_X, n], f[IMPACT_Y, n]]) if iv[HAS_IMPACT, n] else None
        e.action = {"steering": float(f[STEER, n]), "acceleration": float(f[ACC, n])}
        e.check_collisions = bool(iv[CHECK_COLLISIONS, n])
        if f[POLITENESS, n] != e.POLITENESS:
            e.POLITENESS = float(f[POLITENESS, n])
        vehicles.append(e)
    live = {id(e) for e in vehicles + objects}
    for uid in [u for u, e in known.items() if id(e) not in live]:
        del known[uid]
    road.vehicles[:] = vehicles
    road.objects[:] = objects
