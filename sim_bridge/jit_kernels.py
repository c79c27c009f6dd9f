"""The jit engine's compiled step (numba): highway-env's vehicle logic on the arrays of ``sim_bridge.jit_state``.

Each function restates one highway-env 1.12.1 method (named in its doc) for the three scenarios, in the same
order of operations, so that results agree with stock to rounding: numba's ``sin``/``cos``/``arctan``/``arcsin``/
``tan``/``pow`` are libm's where numpy may use SVML (last-bit differences), and 2-vector dot products are
``a*b + c*d`` where numpy's BLAS may fuse them. Every discrete rule (lane choice, MOBIL, the first of equal
candidates, impacts, spawns) is stock's. Random numbers come from each environment's own ``np.random.Generator``
(numba draws the same stream as numpy), in stock's order.

One call steps K environments (``step_batch``); environment k touches only row k of every array.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from sim_bridge.jit_state import (
    ACC,
    CHECK_COLLISIONS,
    COLLIDABLE,
    CRASHED,
    DIAGONAL,
    E_RAMP_SPEED,
    E_TIME,
    EGO,
    FAILED,
    HAS_IMPACT,
    HEADING,
    I_ACCELERATION,
    I_COLLISION,
    I_COLLISION_COST,
    I_COMFORT,
    I_FAILURE,
    I_LANE_CHANGE,
    I_MERGE_COST,
    I_SAFETY,
    I_SPEED,
    I_SPEED_REWARD,
    I_SUCCESS,
    I_TERMINATED,
    I_TIME,
    I_TRUNCATED,
    IMPACT_X,
    IMPACT_Y,
    KIND,
    L_AMP,
    L_BLIND,
    L_COLUMN,
    L_DX,
    L_DY,
    L_FORBIDDEN,
    L_HEADING,
    L_ID,
    L_LENGTH,
    L_LX,
    L_LY,
    L_PHASE,
    L_PULSE,
    L_RAMP,
    L_ROAD,
    L_SINE,
    L_SPEED_LIMIT,
    L_SX,
    L_SY,
    L_WIDTH,
    LANE,
    LANE_CHANGE,
    LENGTH,
    MAX_BRAKING,
    N_OBJ,
    N_VEH,
    NEXT_UID,
    OBSTACLE,
    P_A1,
    P_A2,
    P_A3,
    P_A4,
    P_A5,
    P_A6,
    P_ACC_RANGE,
    P_AHEAD,
    P_BEHIND,
    P_BOUNDARY_RANGE,
    P_DT,
    P_DURATION,
    P_EGO_IDM,
    P_EGO_SPEED_RANGE,
    P_FRAMES,
    P_LANE_WIDTH,
    P_LANES,
    P_MAIN_COLUMNS,
    P_MAIN_LANES,
    P_MAX_COUNT,
    P_MERGE_END,
    P_MERGE_START,
    P_N_SLOTS,
    P_PERCEPTION,
    P_PERIOD,
    P_SCENARIO,
    P_SPACING_MEAN,
    P_SPACING_MIN,
    P_SPEED_RANGE,
    P_SUCCESS_X,
    P_TRAFFIC_COLLISIONS,
    P_TRAFFIC_POLITENESS,
    P_TS_MAX,
    P_TS_MIN,
    P_TS_STEP,
    P_V_MAX,
    P_V_MIN,
    P_VY_RANGE,
    P_X_END,
    P_X_RANGE,
    P_X_START,
    P_Y_RANGE,
    POLITENESS,
    RAMP,
    SPEED,
    STEER,
    STEPS,
    TARGET_LANE,
    TARGET_SPEED,
    TIMER,
    TRAFFIC,
    UID,
    WIDTH,
    X,
    Y,
)
from sim_bridge.vehicles import ACCELERATE, DECELERATE, LANE_LEFT, LANE_RIGHT, RampVehicle

# highway-env's class constants (read here, frozen into the compiled code).
ACC_MAX = float(IDMVehicle.ACC_MAX)
COMFORT_ACC_MAX = float(IDMVehicle.COMFORT_ACC_MAX)
COMFORT_ACC_MIN = float(IDMVehicle.COMFORT_ACC_MIN)
DISTANCE_WANTED = float(IDMVehicle.DISTANCE_WANTED)
TIME_WANTED = float(IDMVehicle.TIME_WANTED)
MIN_ACC_GAIN = float(IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN)
if IDMVehicle.DELTA != 4:  # _power4
    raise ImportError(f"the jit engine assumes IDM's exponent 4, not {IDMVehicle.DELTA}")
LANE_CHANGE_DELAY = float(IDMVehicle.LANE_CHANGE_DELAY)
TAU_PURSUIT = float(IDMVehicle.TAU_PURSUIT)
KP_A = float(IDMVehicle.KP_A)
KP_HEADING = float(IDMVehicle.KP_HEADING)
KP_LATERAL = float(IDMVehicle.KP_LATERAL)
MAX_STEERING = float(IDMVehicle.MAX_STEERING_ANGLE)
MAX_SPEED = float(Vehicle.MAX_SPEED)
MIN_SPEED = float(Vehicle.MIN_SPEED)
VEHICLE_LENGTH = float(AbstractLane.VEHICLE_LENGTH)
SQRT_AB = 2 * math.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN)  # desired_gap's 2 * np.sqrt(ab)
END_MARGIN = float(RampVehicle.END_MARGIN)
DEFAULT_POLITENESS = float(IDMVehicle.POLITENESS)
DEFAULT_MAX_BRAKING = float(IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED)
CAR_LENGTH, CAR_WIDTH = float(Vehicle.LENGTH), float(Vehicle.WIDTH)
CAR_DIAGONAL = float(np.sqrt(Vehicle.LENGTH**2 + Vehicle.WIDTH**2))  # RoadObject.diagonal
PI = math.pi
TWO_PI = 2 * math.pi
QUARTER_PI = math.pi / 4


# ---------------------------------------------------------------------------------------------- utils, lanes
@intrinsic
def _borrowed(typingctx, arr):
    """``arr`` with a null meminfo: numba then skips its reference counting (an atomic add per binding, which
    the hot loops would otherwise pay on every inlined call). Valid only while the caller holds ``arr``."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        ary = context.make_array(arr)(context, builder, value=args[0])
        ary.meminfo = cgutils.get_null_value(ary.meminfo.type)
        return ary._getvalue()

    return arr(arr), codegen


@njit(cache=True, inline="always")
def _not_zero(x):
    """utils.not_zero"""
    if abs(x) > 1e-2:
        return x
    if x >= 0:
        return 1e-2
    return -1e-2


@njit(cache=True, inline="always")
def _wrap(x):
    """utils.wrap_to_pi (numba's float % is Python's; a value already in [0, 2 pi) is its own remainder)"""
    a = x + PI
    if not (0.0 <= a < TWO_PI):
        a = a % TWO_PI
    return a - PI


# libm's sin, tan, asin, atan of +-0 are that zero and cos(+-0) is 1, exactly: skipping the call there changes no
# bit, and most vehicles drive straight along a lane centre (lateral offset, heading and steering all zero).
@njit(cache=True, inline="always")
def _sin(x):
    return x if x == 0.0 else math.sin(x)


@njit(cache=True, inline="always")
def _cos(x):
    return 1.0 if x == 0.0 else math.cos(x)


@njit(cache=True, inline="always")
def _tan(x):
    return x if x == 0.0 else math.tan(x)


@njit(cache=True, inline="always")
def _asin(x):
    return x if x == 0.0 else math.asin(x)


@njit(cache=True, inline="always")
def _atan(x):
    return x if x == 0.0 else math.atan(x)


@njit(cache=True, inline="always")
def _power4(x):
    """x ** IDMVehicle.DELTA (4): two squarings, within an ulp or two of pow"""
    x2 = x * x
    return x2 * x2


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return min(max(x, lo), hi)


@njit(cache=True, inline="always")
def local(lf, li, lane, px, py):
    """StraightLane / SineLane.local_coordinates"""
    dx = px - lf[lane, L_SX]
    dy = py - lf[lane, L_SY]
    s = dx * lf[lane, L_DX] + dy * lf[lane, L_DY]
    r = dx * lf[lane, L_LX] + dy * lf[lane, L_LY]
    if li[lane, L_SINE]:
        r = r - lf[lane, L_AMP] * _sin(lf[lane, L_PULSE] * s + lf[lane, L_PHASE])
    return s, r


@njit(cache=True, inline="always")
def heading_at(lf, li, lane, s):
    """StraightLane / SineLane.heading_at"""
    if li[lane, L_SINE]:
        return lf[lane, L_HEADING] + _atan(
            lf[lane, L_AMP] * lf[lane, L_PULSE] * _cos(lf[lane, L_PULSE] * s + lf[lane, L_PHASE])
        )
    return lf[lane, L_HEADING]


@njit(cache=True, inline="always")
def lane_position(lf, li, lane, s, lateral):
    """StraightLane / SineLane.position"""
    if li[lane, L_SINE]:
        lateral = lateral + lf[lane, L_AMP] * _sin(lf[lane, L_PULSE] * s + lf[lane, L_PHASE])
    return (
        lf[lane, L_SX] + s * lf[lane, L_DX] + lateral * lf[lane, L_LX],
        lf[lane, L_SY] + s * lf[lane, L_DY] + lateral * lf[lane, L_LY],
    )


@njit(cache=True, inline="always")
def lane_distance(lf, li, lane, px, py):
    """AbstractLane.distance"""
    s, r = local(lf, li, lane, px, py)
    return abs(r) + max(s - lf[lane, L_LENGTH], 0.0) + max(0.0 - s, 0.0)


@njit(cache=True, inline="always")
def reachable(lf, li, lane, px, py):
    """AbstractLane.is_reachable_from"""
    if li[lane, L_FORBIDDEN]:
        return False
    s, r = local(lf, li, lane, px, py)
    return abs(r) <= 2 * lf[lane, L_WIDTH] and 0 <= s < lf[lane, L_LENGTH] + VEHICLE_LENGTH


@njit(cache=True, inline="always")
def closest_lane(lf, li, px, py, heading):
    """RoadNetwork.get_closest_lane_index (distance_with_heading; the first of equal distances)"""
    best, best_d = 0, np.inf
    for lane in range(lf.shape[0]):
        s, r = local(lf, li, lane, px, py)
        d = abs(r) + max(s - lf[lane, L_LENGTH], 0.0) + max(0.0 - s, 0.0)
        d = d + 1.0 * abs(_wrap(heading - heading_at(lf, li, lane, s)))
        if d < best_d:
            best, best_d = lane, d
    return best


@njit(cache=True)
def next_lane(tables, lane, px, py):
    """RoadNetwork.next_lane without a route: the closest lane of the next roads (stock's tie rules)."""
    lf, li, _, _, _, road_lanes, road_n, road_next, road_next_n = tables
    road = li[lane, L_ROAD]
    if road_next_n[road] < 0:  # graph[_to] is missing: KeyError, the lane is kept
        return lane
    s, _ = local(lf, li, lane, px, py)
    qx, qy = lane_position(lf, li, lane, s, 0.0)
    best, best_d = -1, np.inf
    for m in range(road_next_n[road]):
        nr = road_next[road, m]
        if road_n[nr] == road_n[road]:
            candidate = road_lanes[nr, li[lane, L_ID]]
        else:
            candidate, cd = road_lanes[nr, 0], lane_distance(lf, li, road_lanes[nr, 0], qx, qy)
            for i in range(1, road_n[nr]):
                d = lane_distance(lf, li, road_lanes[nr, i], qx, qy)
                if d < cd:
                    candidate, cd = road_lanes[nr, i], d
        d = lane_distance(lf, li, candidate, qx, qy)
        if best < 0 or d < best_d:
            best, best_d = candidate, d
    return best


# ---------------------------------------------------------------------------------------------- vehicles
@njit(cache=True)
def freeze(lf, li, f, n_ent, fz):
    """What act() reads of the frozen road, once per sub-step: every entity's coordinates on every lane
    (fz[L], fz[n + L]), whether it is on the lane with Road.neighbour_vehicles' margin of 1 m (fz[2n + L]), and
    its heading's cos, sin (fz[3n], fz[3n + 1]) for its velocity and direction."""
    n = lf.shape[0]
    for e in range(n_ent):
        px, py = f[X, e], f[Y, e]
        for lane in range(n):
            s, r = local(lf, li, lane, px, py)
            fz[lane, e], fz[n + lane, e] = s, r
            on = abs(r) <= lf[lane, L_WIDTH] / 2 + 1 and -VEHICLE_LENGTH <= s < lf[lane, L_LENGTH] + VEHICLE_LENGTH
            fz[2 * n + lane, e] = 1.0 if on else 0.0
        fz[3 * n, e], fz[3 * n + 1, e] = _cos(f[HEADING, e]), _sin(f[HEADING, e])


@njit(cache=True, inline="always")
def neighbours(tables, fz, n_ent, q, lane):
    """Road.neighbour_vehicles(q, lane): (front, rear) entity indices, -1 for none."""
    nb_lane, nb_off, nb_n = tables[2], tables[3], tables[4]
    n = tables[0].shape[0]
    s = fz[lane, q]
    front, rear = -1, -1
    s_front, s_rear = 0.0, 0.0
    for e in range(n_ent):
        if e == q:
            continue
        for m in range(nb_n[lane]):
            search = nb_lane[lane, m]
            if fz[2 * n + search, e] == 0.0:
                continue
            s_v = fz[search, e] + nb_off[lane, m]
            if s <= s_v and (front < 0 or s_v <= s_front):
                s_front, front = s_v, e
            if s_v < s and (rear < 0 or s_v > s_rear):
                s_rear, rear = s_v, e
            break
    return front, rear


@njit(cache=True, inline="always")
def desired_gap(f, fz, ego, front):
    """IDMVehicle.desired_gap (projected)"""
    n3 = fz.shape[0] - 2
    c, s = fz[n3, ego], fz[n3 + 1, ego]
    v = f[SPEED, ego]
    vf = f[SPEED, front]
    dv = (v * c - vf * fz[n3, front]) * c + (v * s - vf * fz[n3 + 1, front]) * s
    return DISTANCE_WANTED + v * TIME_WANTED + v * dv / SQRT_AB


@njit(cache=True, inline="always")
def idm(tables, f, iv, fz, ego, front):
    """IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front); -1 is None; an obstacle as ego gives 0."""
    if ego < 0 or iv[KIND, ego] == OBSTACLE:
        return 0.0
    lf = tables[0]
    lane = iv[LANE, ego]
    target = f[TARGET_SPEED, ego]
    limit = lf[lane, L_SPEED_LIMIT]
    if not math.isnan(limit):
        target = _clip(target, 0.0, limit)
    acc = COMFORT_ACC_MAX * (1 - _power4(max(f[SPEED, ego], 0.0) / abs(_not_zero(target))))
    if front >= 0:
        d = fz[lane, front] - fz[lane, ego]
        ratio = desired_gap(f, fz, ego, front) / _not_zero(d)
        acc -= COMFORT_ACC_MAX * (ratio * ratio)
    return acc


@njit(cache=True, inline="always")
def steering(tables, f, fz, i, target_lane):
    """ControlledVehicle.steering_control, clipped as the vehicles' act() clips it."""
    lf, li = tables[0], tables[1]
    s, r = fz[target_lane, i], fz[lf.shape[0] + target_lane, i]
    v = f[SPEED, i]
    future_heading = heading_at(lf, li, target_lane, s + v * TAU_PURSUIT)
    lateral_speed_command = -KP_LATERAL * r
    heading_command = _asin(_clip(lateral_speed_command / _not_zero(v), -1.0, 1.0))
    heading_ref = future_heading + _clip(heading_command, -QUARTER_PI, QUARTER_PI)
    heading_rate = KP_HEADING * _wrap(heading_ref - f[HEADING, i])
    slip = _asin(_clip(f[LENGTH, i] / 2 / _not_zero(v) * heading_rate, -1.0, 1.0))
    angle = _atan(2 * _tan(slip))
    return _clip(angle, -MAX_STEERING, MAX_STEERING)


@njit(cache=True, inline="always")
def follow_road(tables, f, iv, fz, i):
    """ControlledVehicle.follow_road"""
    lf = tables[0]
    target = iv[TARGET_LANE, i]
    s = fz[target, i]
    if s > lf[target, L_LENGTH] - VEHICLE_LENGTH / 2:
        iv[TARGET_LANE, i] = next_lane(tables, target, f[X, i], f[Y, i])


@njit(cache=True, inline="always")
def mobil(tables, f, iv, fz, n_ent, i, lane):
    """IDMVehicle.mobil (no route)"""
    new_pre, new_fol = neighbours(tables, fz, n_ent, i, lane)
    new_fol_a = idm(tables, f, iv, fz, new_fol, new_pre)
    new_fol_pred_a = idm(tables, f, iv, fz, new_fol, i)
    if new_fol_pred_a < -f[MAX_BRAKING, i]:
        return False
    old_pre, old_fol = neighbours(tables, fz, n_ent, i, iv[LANE, i])
    self_pred_a = idm(tables, f, iv, fz, i, new_pre)
    self_a = idm(tables, f, iv, fz, i, old_pre)
    old_fol_a = idm(tables, f, iv, fz, old_fol, i)
    old_fol_pred_a = idm(tables, f, iv, fz, old_fol, old_pre)
    jerk = self_pred_a - self_a + f[POLITENESS, i] * (new_fol_pred_a - new_fol_a + old_fol_pred_a - old_fol_a)
    return not (jerk < MIN_ACC_GAIN)


@njit(cache=True, inline="always")
def change_lane_policy(tables, f, iv, fz, n_veh, n_ent, i):
    """IDMVehicle.change_lane_policy"""
    lf, li, road_lanes, road_n = tables[0], tables[1], tables[5], tables[6]
    lane, target = iv[LANE, i], iv[TARGET_LANE, i]
    if lane != target:
        if li[lane, L_ROAD] == li[target, L_ROAD]:
            for v in range(n_veh):
                if v != i and iv[LANE, v] != target and iv[TARGET_LANE, v] == target:
                    d = fz[lane, v] - fz[lane, i]
                    d_star = desired_gap(f, fz, i, v)
                    if 0 < d < d_star:
                        iv[TARGET_LANE, i] = lane
                        break
        return
    if not (f[TIMER, i] > LANE_CHANGE_DELAY):  # utils.do_every
        return
    f[TIMER, i] = 0.0
    road, lane_id = li[lane, L_ROAD], li[lane, L_ID]
    for side in (lane_id - 1, lane_id + 1):  # RoadNetwork.side_lanes: left, then right
        if side < 0 or side >= road_n[road]:
            continue
        candidate = road_lanes[road, side]
        if not reachable(lf, li, candidate, f[X, i], f[Y, i]):
            continue
        if abs(f[SPEED, i]) < 1:
            continue
        if mobil(tables, f, iv, fz, n_ent, i, candidate):
            iv[TARGET_LANE, i] = candidate


@njit(cache=True, inline="always")
def act_traffic(tables, f, iv, fz, n_veh, n_ent, i):
    """IDMVehicle.act"""
    if iv[CRASHED, i]:
        return
    follow_road(tables, f, iv, fz, i)
    if iv[LANE_CHANGE, i]:
        change_lane_policy(tables, f, iv, fz, n_veh, n_ent, i)
    steer = steering(tables, f, fz, i, iv[TARGET_LANE, i])
    front, _ = neighbours(tables, fz, n_ent, i, iv[LANE, i])
    acc = idm(tables, f, iv, fz, i, front)
    if iv[LANE, i] != iv[TARGET_LANE, i]:
        front, _ = neighbours(tables, fz, n_ent, i, iv[TARGET_LANE, i])
        other = idm(tables, f, iv, fz, i, front)
        if other < acc:
            acc = other
    f[ACC, i] = _clip(acc, -ACC_MAX, ACC_MAX)
    f[STEER, i] = steer


@njit(cache=True, inline="always")
def act_ego(tables, f, iv, fz, n_ent, i, ego_idm):
    """EgoVehicle.act"""
    if iv[CRASHED, i]:
        return
    follow_road(tables, f, iv, fz, i)
    steer = steering(tables, f, fz, i, iv[TARGET_LANE, i])
    if ego_idm:
        front, _ = neighbours(tables, fz, n_ent, i, iv[LANE, i])
        if front >= 0 and iv[KIND, front] == OBSTACLE:  # _leader: the lane end is no leader
            front = -1
        acc = idm(tables, f, iv, fz, i, front)
        if iv[LANE, i] != iv[TARGET_LANE, i]:
            front, _ = neighbours(tables, fz, n_ent, i, iv[TARGET_LANE, i])
            if front >= 0 and iv[KIND, front] == OBSTACLE:
                front = -1
            other = idm(tables, f, iv, fz, i, front)
            if other < acc:
                acc = other
    else:
        acc = KP_A * (f[TARGET_SPEED, i] - f[SPEED, i])
    f[ACC, i] = _clip(acc, -ACC_MAX, ACC_MAX)
    f[STEER, i] = steer


@njit(cache=True, inline="always")
def visible_leader(tables, f, iv, fz, n_ent, i):
    """RampVehicle.visible_leader"""
    li = tables[1]
    v = f[SPEED, i]
    stopping = v**2 / (2 * -COMFORT_ACC_MIN) + END_MARGIN
    best, best_dx = -1, np.inf
    for e in range(n_ent):
        if e == i or not li[iv[LANE, e], L_RAMP]:
            continue
        dx = f[X, e] - f[X, i]
        if 0.0 <= dx < best_dx and (iv[KIND, e] != OBSTACLE or dx <= stopping):
            best, best_dx = e, dx
    return best


@njit(cache=True, inline="always")
def act_ramp(tables, f, iv, fz, n_ent, i):
    """RampVehicle.act on the ramp and the acceleration lane (merge_policy, gap_acceptable); elsewhere it is an
    IDMVehicle (act_traffic)."""
    lf, li, road_lanes, road_n = tables[0], tables[1], tables[5], tables[6]
    if iv[CRASHED, i]:
        return
    follow_road(tables, f, iv, fz, i)
    lane = iv[LANE, i]
    if not li[lane, L_BLIND] and lane == iv[TARGET_LANE, i]:
        road, side = li[lane, L_ROAD], li[lane, L_ID] - 1
        if 0 <= side < road_n[road]:
            target = road_lanes[road, side]
            if reachable(lf, li, target, f[X, i], f[Y, i]):
                bound = -f[MAX_BRAKING, i]
                leader, follower = neighbours(tables, fz, n_ent, i, target)
                ok = not (follower >= 0 and idm(tables, f, iv, fz, follower, i) < bound)
                if ok and idm(tables, f, iv, fz, i, leader) >= bound:
                    iv[TARGET_LANE, i] = target
    steer = steering(tables, f, fz, i, iv[TARGET_LANE, i])
    acc = idm(tables, f, iv, fz, i, visible_leader(tables, f, iv, fz, n_ent, i))
    if iv[TARGET_LANE, i] != iv[LANE, i]:
        leader, _ = neighbours(tables, fz, n_ent, i, iv[TARGET_LANE, i])
        other = idm(tables, f, iv, fz, i, leader)
        if other < acc:
            acc = other
    f[ACC, i] = _clip(acc, -ACC_MAX, ACC_MAX)
    f[STEER, i] = steer


@njit(cache=True, inline="always")
def move(tables, f, iv, i, dt):
    """IDMVehicle.step + Vehicle.step (clip_actions, kinematics, impact, lane lookup); RampVehicle's standstill."""
    if iv[KIND, i] == RAMP:
        f[ACC, i] = max(f[ACC, i], -f[SPEED, i] / dt)
    f[TIMER, i] += dt
    v = f[SPEED, i]
    if iv[CRASHED, i]:
        f[STEER, i] = 0.0
        f[ACC, i] = -1.0 * v
    if v > MAX_SPEED:
        f[ACC, i] = min(f[ACC, i], 1.0 * (MAX_SPEED - v))
    elif v < MIN_SPEED:
        f[ACC, i] = max(f[ACC, i], 1.0 * (MIN_SPEED - v))
    beta = _atan(1 / 2 * _tan(f[STEER, i]))
    h = f[HEADING, i]
    vx, vy = v * _cos(h + beta), v * _sin(h + beta)
    f[X, i] += vx * dt
    f[Y, i] += vy * dt
    if iv[HAS_IMPACT, i]:
        f[X, i] += f[IMPACT_X, i]
        f[Y, i] += f[IMPACT_Y, i]
        iv[CRASHED, i] = 1
        iv[HAS_IMPACT, i] = 0
    f[HEADING, i] = h + v * _sin(beta) / (f[LENGTH, i] / 2) * dt
    f[SPEED, i] = v + f[ACC, i] * dt
    iv[LANE, i] = closest_lane(tables[0], tables[1], f[X, i], f[Y, i], f[HEADING, i])


@njit(cache=True, inline="always")
def _polygon(f, e, out):
    """RoadObject.polygon: 5 points (the first repeated)"""
    c, s = _cos(f[HEADING, e]), _sin(f[HEADING, e])
    hl, hw = f[LENGTH, e] / 2, f[WIDTH, e] / 2
    corners = ((-hl, -hw), (-hl, hw), (hl, hw), (hl, -hw))
    for k in range(4):
        ax, ay = corners[k]
        out[k, 0] = c * ax + -s * ay + f[X, e]
        out[k, 1] = s * ax + c * ay + f[Y, e]
    out[4, 0], out[4, 1] = out[0, 0], out[0, 1]


@njit(cache=True, inline="always")
def _project(poly, nx, ny):
    lo, hi = np.inf, -np.inf
    for k in range(5):
        p = poly[k, 0] * nx + poly[k, 1] * ny
        if p < lo:
            lo = p
        if p > hi:
            hi = p
    return lo, hi


@njit(cache=True, inline="always")
def _interval_distance(min_a, max_a, min_b, max_b):
    return min_b - max_a if min_a < min_b else min_a - max_b


@njit(cache=True)
def polygons_intersecting(a, b, dax, day, dbx, dby):
    """utils.are_polygons_intersecting: (intersecting, will_intersect, translation x, y)"""
    intersecting = will = True
    min_distance = np.inf
    axis_x, axis_y = 0.0, 0.0
    for which in range(2):
        poly = a if which == 0 else b
        for k in range(4):
            nx, ny = -poly[k + 1, 1] + poly[k, 1], poly[k + 1, 0] - poly[k, 0]
            norm = math.sqrt(nx * nx + ny * ny)
            nx, ny = nx / norm, ny / norm
            min_a, max_a = _project(a, nx, ny)
            min_b, max_b = _project(b, nx, ny)
            if _interval_distance(min_a, max_a, min_b, max_b) > 0:
                intersecting = False
            vp = nx * (dax - dbx) + ny * (day - dby)
            if vp < 0:
                min_a += vp
            else:
                max_a += vp
            distance = _interval_distance(min_a, max_a, min_b, max_b)
            if distance > 0:
                will = False
            if not intersecting and not will:
                break
            if abs(distance) < min_distance:
                min_distance = abs(distance)
                cx = (((a[0, 0] + a[1, 0]) + a[2, 0]) + a[3, 0]) / 4 - (((b[0, 0] + b[1, 0]) + b[2, 0]) + b[3, 0]) / 4
                cy = (((a[0, 1] + a[1, 1]) + a[2, 1]) + a[3, 1]) / 4 - (((b[0, 1] + b[1, 1]) + b[2, 1]) + b[3, 1]) / 4
                if cx * nx + cy * ny > 0:
                    axis_x, axis_y = nx, ny
                else:
                    axis_x, axis_y = -nx, -ny
    if will:
        return intersecting, True, min_distance * axis_x, min_distance * axis_y
    return intersecting, False, 0.0, 0.0


@njit(cache=True)
def handle_collision(f, iv, a, b, dt, pa, pb):
    """RoadObject.handle_collisions(a, b) past its early exits (road_substep tests them; every entity is solid)"""
    _polygon(f, a, pa)
    _polygon(f, b, pb)
    ha, hb = f[HEADING, a], f[HEADING, b]
    intersecting, will, tx, ty = polygons_intersecting(
        pa,
        pb,
        f[SPEED, a] * _cos(ha) * dt,
        f[SPEED, a] * _sin(ha) * dt,
        f[SPEED, b] * _cos(hb) * dt,
        f[SPEED, b] * _sin(hb) * dt,
    )
    if will:
        if iv[KIND, b] == OBSTACLE:
            f[IMPACT_X, a], f[IMPACT_Y, a], iv[HAS_IMPACT, a] = tx, ty, 1
        elif iv[KIND, a] == OBSTACLE:
            f[IMPACT_X, b], f[IMPACT_Y, b], iv[HAS_IMPACT, b] = tx, ty, 1
        else:
            f[IMPACT_X, a], f[IMPACT_Y, a], iv[HAS_IMPACT, a] = tx / 2, ty / 2, 1
            f[IMPACT_X, b], f[IMPACT_Y, b], iv[HAS_IMPACT, b] = -tx / 2, -ty / 2, 1
    if intersecting:
        iv[CRASHED, a] = 1
        iv[CRASHED, b] = 1


# ---------------------------------------------------------------------------------------------- the road
@njit(cache=True, inline="always")
def _collide_pair(f, iv, i, j, dt, pa, pb):
    """handle_collisions(i, j) with its early exits here, so that the (rare) full check is the only call"""
    if not (iv[CHECK_COLLISIONS, i] or iv[CHECK_COLLISIONS, j]) or not (iv[COLLIDABLE, i] and iv[COLLIDABLE, j]):
        return
    dx, dy = f[X, j] - f[X, i], f[Y, j] - f[Y, i]
    if math.sqrt(dx * dx + dy * dy) > (f[DIAGONAL, i] + f[DIAGONAL, j]) / 2 + f[SPEED, i] * dt:
        return
    handle_collision(f, iv, i, j, dt, pa, pb)


@njit(cache=True)
def act_all(tables, f, iv, fz, n_veh, n_ent, ego_idm):
    """Road.act: every vehicle decides, in order. The per-kind methods are inlined here, once each: a call per
    vehicle would pay the arrays' reference counts on every call."""
    li = tables[1]
    for i in range(n_veh):
        kind = iv[KIND, i]
        if kind == EGO:
            act_ego(tables, f, iv, fz, n_ent, i, ego_idm)
        elif kind == RAMP and li[iv[LANE, i], L_RAMP]:
            act_ramp(tables, f, iv, fz, n_ent, i)
        else:
            act_traffic(tables, f, iv, fz, n_veh, n_ent, i)


@njit(cache=True)
def move_all(tables, f, iv, n_veh, dt):
    """The vehicles' step(dt), in order."""
    for i in range(n_veh):
        move(tables, f, iv, i, dt)


@njit(cache=True)
def road_substep(tables, f, iv, fz, n_veh, n_obj, dt, ego_idm, pa, pb, checkers):
    """Road.act then Road.step: every vehicle decides (in order), moves, then collisions in stock's pair order."""
    n_ent = n_veh + n_obj
    freeze(tables[0], tables[1], f, n_ent, fz)  # nothing moves until every vehicle has decided
    act_all(tables, f, iv, fz, n_veh, n_ent, ego_idm)
    move_all(tables, f, iv, n_veh, dt)
    # Stock's pairs (i, j > i: the later vehicles, then the objects), in its order; a pair where neither checks
    # collisions does nothing, so a vehicle that does not check only meets the (few) entities that do.
    n_check = 0
    for e in range(n_ent):
        if iv[CHECK_COLLISIONS, e]:
            checkers[n_check] = e
            n_check += 1
    for i in range(n_veh):
        if iv[CHECK_COLLISIONS, i]:
            for j in range(i + 1, n_ent):
                _collide_pair(f, iv, i, j, dt, pa, pb)
        else:
            for c in range(n_check):
                if checkers[c] > i:
                    _collide_pair(f, iv, i, checkers[c], dt, pa, pb)


@njit(cache=True)
def command(tables, params, f, iv, ego, action):
    """EgoVehicle.command: True when a lane change was started."""
    lf, li, road_lanes, road_n = tables[0], tables[1], tables[5], tables[6]
    if action == ACCELERATE:
        f[TARGET_SPEED, ego] = min(f[TARGET_SPEED, ego] + params[P_TS_STEP], params[P_TS_MAX])
    elif action == DECELERATE:
        f[TARGET_SPEED, ego] = max(f[TARGET_SPEED, ego] - params[P_TS_STEP], params[P_TS_MIN])
    elif action in (LANE_LEFT, LANE_RIGHT):
        target = iv[TARGET_LANE, ego]
        road = li[target, L_ROAD]
        new_id = li[target, L_ID] - 1 if action == LANE_LEFT else li[target, L_ID] + 1
        if not (0 <= new_id < min(road_n[road], int(params[P_MAIN_LANES]))):
            return False
        candidate = road_lanes[road, new_id]
        if not reachable(lf, li, candidate, f[X, ego], f[Y, ego]):
            return False
        iv[TARGET_LANE, ego] = candidate
        return True
    return False


@njit(cache=True, inline="always")
def _gap(params, rng):
    """Traffic.gap"""
    extra = params[P_SPACING_MEAN] - params[P_SPACING_MIN]
    return params[P_SPACING_MIN] + (rng.exponential(extra) if extra > 0 else 0.0)


@njit(cache=True)
def _spawn(tables, params, bands, f, iv, env_i, rng, lane, x, speed):
    """Traffic.spawn: an IDM vehicle on the main lane's centre, inserted after the vehicles (before the objects)."""
    n_veh, n_obj = env_i[N_VEH], env_i[N_OBJ]
    owned = 0
    for i in range(n_veh):
        owned += iv[KIND, i] == TRAFFIC
    if owned >= params[P_MAX_COUNT] or n_veh + n_obj >= f.shape[1]:
        return False
    target = rng.uniform(bands[lane, 0], bands[lane, 1])
    for j in range(n_veh + n_obj - 1, n_veh - 1, -1):  # shift the objects one place
        f[:, j + 1] = f[:, j]
        iv[:, j + 1] = iv[:, j]
    n = n_veh
    f[:, n] = 0.0
    iv[:, n] = 0
    y = lane * params[P_LANE_WIDTH]
    f[X, n], f[Y, n], f[SPEED, n] = x, y, speed
    f[TARGET_SPEED, n] = target if target != 0 else speed
    f[TIMER, n] = ((x + y) * PI) % LANE_CHANGE_DELAY
    f[POLITENESS, n] = params[P_TRAFFIC_POLITENESS] if params[P_TRAFFIC_POLITENESS] != 0 else DEFAULT_POLITENESS
    f[MAX_BRAKING, n] = DEFAULT_MAX_BRAKING
    f[LENGTH, n], f[WIDTH, n], f[DIAGONAL, n] = CAR_LENGTH, CAR_WIDTH, CAR_DIAGONAL
    lane_index = closest_lane(tables[0], tables[1], x, y, 0.0)
    iv[LANE, n], iv[TARGET_LANE, n], iv[KIND, n] = lane_index, lane_index, TRAFFIC
    iv[CHECK_COLLISIONS, n] = int(params[P_TRAFFIC_COLLISIONS] != 0)
    iv[COLLIDABLE, n], iv[LANE_CHANGE, n] = 1, 1
    iv[UID, n] = env_i[NEXT_UID]
    env_i[NEXT_UID] += 1
    env_i[N_VEH] = n_veh + 1
    return True


@njit(cache=True)
def maintain(tables, params, bands, f, iv, env_i, rng, ego):
    """Traffic.maintain: drop the traffic outside the window (order kept), refill every lane at both ends."""
    li = tables[1]
    ego_x = f[X, ego]
    margin = 10.0
    lo_keep = ego_x - params[P_BEHIND] - margin
    hi_keep = ego_x + params[P_AHEAD] + margin
    n_veh, n_obj = env_i[N_VEH], env_i[N_OBJ]
    kept = 0
    for i in range(n_veh + n_obj):
        gone = i < n_veh and iv[KIND, i] == TRAFFIC and not (lo_keep <= f[X, i] <= hi_keep)
        if gone:
            continue
        if kept != i:
            f[:, kept] = f[:, i]
            iv[:, kept] = iv[:, i]
        kept += 1
    n_veh = kept - n_obj
    env_i[N_VEH] = n_veh
    lo = max(ego_x - params[P_BEHIND], params[P_X_START])
    hi = min(ego_x + params[P_AHEAD], params[P_X_END] - 1.0)
    xs = f[X, :n_veh].copy()
    speeds = f[SPEED, :n_veh].copy()
    columns = np.empty(n_veh, dtype=np.int64)
    for i in range(n_veh):
        columns[i] = li[iv[LANE, i], L_COLUMN]
    for lane in range(int(params[P_LANES])):
        front, back = -1, -1
        for i in range(n_veh):
            if columns[i] != lane:
                continue
            if front < 0 or xs[i] > xs[front]:
                front = i
            if back < 0 or xs[i] < xs[back]:
                back = i
        if front < 0:
            continue
        x = xs[front] + _gap(params, rng)
        while x < hi and _spawn(tables, params, bands, f, iv, env_i, rng, lane, x, speeds[front]):
            x += _gap(params, rng)
        x = xs[back] - _gap(params, rng)
        while x > lo and _spawn(tables, params, bands, f, iv, env_i, rng, lane, x, speeds[back]):
            x -= _gap(params, rng)


# ---------------------------------------------------------------------------------------------- observation
@njit(cache=True)
def observe(tables, params, f, iv, env_i, ego, obs):
    """sim_bridge.observation.observe into ``obs`` (float32); returns the leader's index (-1: none)."""
    lf, li = tables[0], tables[1]
    n_ent = env_i[N_VEH] + env_i[N_OBJ]
    lanes = params[P_LANES]
    width = params[P_LANE_WIDTH]
    n_slots = int(params[P_N_SLOTS])
    out = np.zeros((n_slots, 6))
    lane = iv[LANE, ego]
    column = li[lane, L_COLUMN]
    if column < 0:
        column = 0
    ex, ey = f[X, ego], f[Y, ego]
    if column >= lanes:
        right = width / 2 - local(lf, li, lane, ex, ey)[1]
    else:
        main = (lanes - 0.5) * width
        if column >= lanes or params[P_MERGE_START] <= ex <= params[P_MERGE_END]:
            main = main + width
        right = main - ey
    evx = f[SPEED, ego] * _cos(f[HEADING, ego])
    evy = f[SPEED, ego] * _sin(f[HEADING, ego])
    br = params[P_BOUNDARY_RANGE]
    out[0, 0] = 1.0
    out[0, 1] = (ey + width / 2) / br
    out[0, 2] = right / br
    out[0, 3] = evx / params[P_EGO_SPEED_RANGE]
    out[0, 4] = evy / params[P_VY_RANGE]
    out[0, 5] = f[ACC, ego] / params[P_ACC_RANGE]
    perception = params[P_PERCEPTION]
    main_columns = params[P_MAIN_COLUMNS]
    best = np.full(n_slots, -1, dtype=np.int64)
    key = np.full(n_slots, np.inf)
    offsets = (0, 0, -1, -1, 1, 1)
    for e in range(n_ent):
        if e == ego:
            continue
        dx = f[X, e] - ex
        c = li[iv[LANE, e], L_COLUMN]
        if abs(dx) <= perception:
            for row in range(1, 6):
                target = column + offsets[row]
                if c != target or not (0 <= target < main_columns):
                    continue
                front = row == 1 or row == 2 or row == 4
                if (dx > 0) != front:
                    continue
                if abs(dx) < key[row]:
                    key[row], best[row] = abs(dx), e
        if n_slots > 6 and li[iv[LANE, e], L_RAMP] and iv[KIND, e] != OBSTACLE:
            dist = math.hypot(dx, f[Y, e] - ey)
            if dist <= perception and dist < key[6]:
                key[6], best[6] = dist, e
    scale = (params[P_X_RANGE], params[P_Y_RANGE], params[P_SPEED_RANGE], params[P_VY_RANGE], params[P_ACC_RANGE])
    for row in range(1, n_slots):
        e = best[row]
        if e < 0:
            continue
        vx = f[SPEED, e] * _cos(f[HEADING, e])
        vy = f[SPEED, e] * _sin(f[HEADING, e])
        ax = f[ACC, e] if iv[KIND, e] != OBSTACLE else 0.0
        out[row, 0] = 1.0
        out[row, 1] = (f[X, e] - ex) / scale[0]
        out[row, 2] = (f[Y, e] - ey) / scale[1]
        out[row, 3] = (vx - evx) / scale[2]
        out[row, 4] = (vy - evy) / scale[3]
        out[row, 5] = (ax - 0.0) / scale[4]
    k = 0
    for row in range(n_slots):
        for c in range(6):
            obs[k] = np.float32(_clip(out[row, c], -1.0, 1.0))
            k += 1
    return best[1]


# ---------------------------------------------------------------------------------------------- the env step
@njit(cache=True, inline="always")
def _flag(x):
    return 1.0 if x else 0.0


@njit(cache=True)
def _merged(li, params, iv, ego):
    return li[iv[LANE, ego], L_COLUMN] < params[P_LANES]


@njit(cache=True)
def _reward(params, f, iv, env_f, ego, leader, acc, lane_changed, failed, info):
    """sim_bridge.reward.step_reward into info; returns the reward."""
    speed = f[SPEED, ego]
    scaled = (speed - params[P_V_MIN]) / (params[P_V_MAX] - params[P_V_MIN])
    speed_reward = params[P_A1] * min(max(scaled, 0.0), 1.0)
    comfort = params[P_A2] * abs(acc) + params[P_A3] * (1.0 if lane_changed else 0.0)
    safety = 0.0
    if leader >= 0:
        d = f[X, leader] - f[X, ego] - (f[LENGTH, ego] + f[LENGTH, leader]) / 2
        if d < 5.0:
            safety = params[P_A5]
        elif d < 10.0:
            safety = params[P_A5] * (1.0 - (d - 5.0) / 5.0)
    collision = params[P_A4] * (1.0 if (iv[CRASHED, ego] != 0 or failed) else 0.0)
    merge = 0.0
    v_merge = env_f[E_RAMP_SPEED]
    if not math.isnan(v_merge):
        merge = params[P_A6] * min(max((params[P_V_MAX] - v_merge) / params[P_V_MAX], 0.0), 1.0)
    info[I_SPEED_REWARD], info[I_COMFORT], info[I_SAFETY] = speed_reward, comfort, safety
    info[I_COLLISION_COST], info[I_MERGE_COST] = collision, merge
    return speed_reward - ((((0 + comfort) + safety) + collision) + merge)


@njit(cache=True)
def env_step(tables, params, bands, f, iv, env_f, env_i, rng, action, obs, info, fz, pa, pb, checkers):
    """AgrlEnv.step for one environment (the rows given); returns the reward."""
    li = tables[1]
    ego = 0
    lane_changed = command(tables, params, f, iv, ego, action)
    frames = int(params[P_FRAMES])
    dt = params[P_DT]
    ego_idm = params[P_EGO_IDM] != 0
    scenario = int(params[P_SCENARIO])
    acc_sum, n_acc = 0.0, 0
    failed = False
    for _ in range(frames):
        road_substep(tables, f, iv, fz, env_i[N_VEH], env_i[N_OBJ], dt, ego_idm, pa, pb, checkers)
        env_i[STEPS] += 1
        acc_sum += abs(f[ACC, ego])
        n_acc += 1
        frame_failed = False
        if scenario == 2:  # MergingEnv._frame_failed
            front = f[X, ego] + f[LENGTH, ego] / 2
            frame_failed = front >= params[P_MERGE_END] and not _merged(li, params, iv, ego)
        if iv[CRASHED, ego] or frame_failed:
            failed = not iv[CRASHED, ego]
            break
    env_f[E_TIME] += params[P_PERIOD]
    maintain(tables, params, bands, f, iv, env_i, rng, ego)
    leader = observe(tables, params, f, iv, env_i, ego, obs)
    env_f[E_RAMP_SPEED] = np.nan
    if scenario == 1:
        for i in range(env_i[N_VEH]):
            if iv[KIND, i] == RAMP and li[iv[LANE, i], L_RAMP]:
                env_f[E_RAMP_SPEED] = f[SPEED, i]
    crashed = iv[CRASHED, ego] != 0
    env_i[FAILED] = int(failed)
    terminated = crashed or failed
    truncated = not terminated and env_f[E_TIME] >= params[P_DURATION]
    acc = acc_sum / n_acc
    reward = _reward(params, f, iv, env_f, ego, leader, acc, lane_changed, failed, info)
    info[I_SPEED], info[I_ACCELERATION] = f[SPEED, ego], acc
    info[I_COLLISION], info[I_LANE_CHANGE], info[I_TIME] = _flag(crashed), _flag(lane_changed), env_f[E_TIME]
    info[I_TERMINATED], info[I_TRUNCATED] = _flag(terminated), _flag(truncated)
    success = False
    if terminated or truncated:
        if scenario == 0:
            goal = True
        elif scenario == 1:
            goal = f[X, ego] >= params[P_SUCCESS_X]
        else:
            goal = f[X, ego] >= params[P_SUCCESS_X] and _merged(li, params, iv, ego)
        success = truncated and goal
    info[I_SUCCESS], info[I_FAILURE] = _flag(success), _flag(failed)
    return reward


def step_scratch(n_lanes: int, capacity: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``step_batch``'s scratch arrays (pa, pb, fz, checkers), made by its caller, who holds them for the call."""
    return np.empty((5, 2)), np.empty((5, 2)), np.empty((3 * n_lanes + 2, capacity)), np.empty(capacity, np.int64)


@njit(cache=True)
def step_batch(tables, params, bands, f, iv, env_f, env_i, rngs, actions, active, obs, rewards, info, scratch):
    """env_step for every k with active[k]; ``scratch`` is ``step_scratch(len(lanes), capacity)``.

    Every array is borrowed for the loop (see _borrowed), so each must be held by the caller for the whole
    call: an argument is. An array made in here would not be: numba frees a local once its last use has
    passed, which for an array only borrowed from is before the loop, and the loop would then write into
    freed heap."""
    if scratch[2].shape != (3 * tables[0].shape[0] + 2, f.shape[2]) or scratch[3].shape[0] != f.shape[2]:
        raise ValueError("scratch does not fit these tables and this capacity: make it with step_scratch")
    pa, pb, fz, checkers = _borrowed(scratch[0]), _borrowed(scratch[1]), _borrowed(scratch[2]), _borrowed(scratch[3])
    t = (
        _borrowed(tables[0]),
        _borrowed(tables[1]),
        _borrowed(tables[2]),
        _borrowed(tables[3]),
        _borrowed(tables[4]),
        _borrowed(tables[5]),
        _borrowed(tables[6]),
        _borrowed(tables[7]),
        _borrowed(tables[8]),
    )
    p, bd, fb, ib = _borrowed(params), _borrowed(bands), _borrowed(f), _borrowed(iv)
    efb, eib, ob, inf = _borrowed(env_f), _borrowed(env_i), _borrowed(obs), _borrowed(info)
    for k in range(f.shape[0]):
        if active[k]:
            rewards[k] = env_step(
                t, p, bd, fb[k], ib[k], efb[k], eib[k], rngs[k], actions[k], ob[k], inf[k], fz, pa, pb, checkers
            )


@njit(cache=True)
def observe_batch(tables, params, f, iv, env_i, which, obs):
    """The observation of every k in ``which`` (after a reset)."""
    for k in which:
        observe(tables, params, f[k], iv[k], env_i[k], 0, obs[k])
