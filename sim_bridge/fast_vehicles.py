"""highway-env's IDM/MOBIL vehicles with their hot methods on Python floats: same results, less overhead.

``FastIDMVehicle`` (the traffic of ``road_engine: "fast"``) and ``FastEgoVehicle`` (its ego) override the
methods that every vehicle runs every sub-step: ``act``, ``steering_control``, ``acceleration``,
``desired_gap``, ``follow_road``, the lane-change check and the kinematics ``step``. Each mirrors one stock
method line by line with the same floating-point operations in the same order, only on Python floats instead
of numpy scalars. Why that is exact:

- ``+ - * /``, ``abs``, comparisons, ``%`` (CPython's float remainder and numpy's ``npy_divmod`` are the same
  algorithm), ``math.sqrt`` are IEEE operations: numpy float64 and Python float give the same bits;
- ``np.clip(x, a, b)`` is ``minimum(maximum(x, a), b)``; on scalars that is ``min(max(x, a), b)`` (NaN
  propagates the same way: ``max(nan, a)`` and ``min(nan, b)`` return the NaN);
- ``np.dot`` (BLAS, may use FMA) is kept where the vectors are general (``desired_gap``); lane coordinates are
  computed in Python only for straight lanes whose direction is an axis (components -1, 0 or 1: every product
  is exact, so any summation order or FMA gives the same value; only the sign of an exact zero could differ,
  which no later operation here can tell apart), others call the lane's own method;
- transcendental functions: numpy's may differ from libm by an ulp (on AVX-512 machines numpy uses SVML for
  ``tan``, ``arctan``, ``arcsin``, ``power``). ``_pick`` uses the ``math`` function only if it matches numpy's
  on a few thousand samples of the domain used (in practice: same libm, or a different algorithm that differs
  on percents of the inputs), else it calls numpy on the Python float. ``np.power`` is memoised (pure function).

No random numbers are drawn here beyond stock's (``follow_road`` -> ``next_lane`` is stock's code).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from sim_bridge.vehicles import EgoVehicle

if TYPE_CHECKING:
    from highway_env.road.road import LaneIndex


def _pick(np_fn: np.ufunc, math_fn: Callable[[float], float], low: float, high: float) -> Callable[[float], float]:
    """``math_fn`` if it gives numpy's bits on samples of [low, high] (and a few special values), else numpy's."""
    rng = np.random.default_rng(12345)
    samples = np.concatenate(
        [rng.uniform(low, high, 4000), rng.uniform(low, high, 1000) * 1e-3, [0.0, -0.0, low, high, 1e-300, -1e-300]]
    )
    if all(math_fn(x) == float(np_fn(x)) for x in samples.tolist()):
        return math_fn
    return lambda x: float(np_fn(x))


_sin = _pick(np.sin, math.sin, -10.0, 10.0)
_cos = _pick(np.cos, math.cos, -10.0, 10.0)
_tan = _pick(np.tan, math.tan, -1.6, 1.6)
_atan = _pick(np.arctan, math.atan, -10.0, 10.0)
_asin = _pick(np.arcsin, math.asin, -1.0, 1.0)
_POW: dict[tuple[float, float], float] = {}


def _power(x: float, y: float) -> float:
    """``float(np.power(x, y))``, memoised: IDM evaluates the same ratios several times per sub-step."""
    key = (x, y)
    value = _POW.get(key)
    if value is None:
        if len(_POW) > 20_000:
            _POW.clear()
        value = _POW[key] = float(np.power(x, y))
    return value


_TWO_PI = 2 * np.pi
_STOCK_VELOCITY = (RoadObject.velocity, Vehicle.velocity)


def _axis_geometry(lane: AbstractLane) -> tuple | None:
    """(start x, start y, direction, lateral direction, length) of a straight, axis-aligned lane, else None."""
    cached = lane.__dict__.get("_fast_axis_geometry", False)
    if cached is not False:
        return cached
    geometry = None
    if type(lane) is StraightLane:
        d0, d1 = (float(c) for c in lane.direction)
        l0, l1 = (float(c) for c in lane.direction_lateral)
        sx, sy = (float(c) for c in lane.start)
        if all(c in (-1.0, 0.0, 1.0) for c in (d0, d1, l0, l1)) and math.isfinite(sx) and math.isfinite(sy):
            geometry = (sx, sy, d0, d1, l0, l1, float(lane.length), float(lane.heading))
    lane.__dict__["_fast_axis_geometry"] = geometry  # lanes are never moved once built
    return geometry


def local_coordinates(lane: AbstractLane, position: np.ndarray) -> tuple[float, float]:
    """``lane.local_coordinates(position)``: in Python for axis-aligned straight lanes (exact, see above)."""
    g = _axis_geometry(lane)
    if g is None:
        return lane.local_coordinates(position)
    px, py = position.tolist()
    dx, dy = px - g[0], py - g[1]  # StraightLane: delta = position - start; dot(delta, direction), ...
    return dx * g[2] + dy * g[3], dx * g[4] + dy * g[5]


def lane_distance(vehicle: RoadObject, other: RoadObject | None, lane: AbstractLane | None = None) -> float:
    """``RoadObject.lane_distance_to``."""
    if not other:
        return np.nan
    if not lane:
        lane = vehicle.lane
    return local_coordinates(lane, other.position)[0] - local_coordinates(lane, vehicle.position)[0]


def _kinematics(road, entity: RoadObject) -> tuple[np.ndarray, np.ndarray]:
    """(direction, velocity) of an entity, as its own properties compute them; cached while the road is frozen."""
    cache = getattr(road, "_kinematics", None)
    if cache is None:  # outside FastRoad.act(): nothing is frozen
        return entity.direction, entity.velocity
    key = id(entity)
    value = cache.get(key)
    if value is None:
        direction = entity.direction
        # RoadObject.velocity and Vehicle.velocity are ``self.speed * self.direction``: reuse the direction.
        velocity = entity.speed * direction if type(entity).velocity in _STOCK_VELOCITY else entity.velocity
        value = cache[key] = (direction, velocity)
    return value


class _FastIDM(IDMVehicle):
    """The per-sub-step methods of ``IDMVehicle`` and its bases on Python floats (see the module doc)."""

    # ------------------------------------------------------------------ ControlledVehicle
    def follow_road(self) -> None:
        """Mirrors ``ControlledVehicle.follow_road`` (``after_end`` with Python lane coordinates)."""
        network = self.road.network
        lane = network.get_lane(self.target_lane_index)
        if type(lane).after_end is AbstractLane.after_end:
            after_end = local_coordinates(lane, self.position)[0] > lane.length - lane.VEHICLE_LENGTH / 2
        else:
            after_end = lane.after_end(self.position)
        if after_end:
            self.target_lane_index = network.next_lane(
                self.target_lane_index, route=self.route, position=self.position, np_random=self.road.np_random
            )

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """Mirrors ``ControlledVehicle.steering_control`` on Python floats (same operations, same order)."""
        target_lane = self.road.network.get_lane(target_lane_index)
        s, lateral = local_coordinates(target_lane, self.position)
        speed = self.speed
        lane_future_heading = target_lane.heading_at(s + speed * self.TAU_PURSUIT)
        lateral_speed_command = -self.KP_LATERAL * lateral
        heading_command = _asin(min(max(lateral_speed_command / utils.not_zero(speed), -1), 1))
        heading_ref = lane_future_heading + min(max(heading_command, -np.pi / 4), np.pi / 4)
        heading_rate_command = self.KP_HEADING * (((heading_ref - self.heading + np.pi) % _TWO_PI) - np.pi)
        slip_angle = _asin(min(max(self.LENGTH / 2 / utils.not_zero(speed) * heading_rate_command, -1), 1))
        steering_angle = _atan(2 * _tan(slip_angle))
        return float(min(max(steering_angle, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE))

    # ------------------------------------------------------------------ IDM
    def acceleration(
        self, ego_vehicle: ControlledVehicle, front_vehicle: Vehicle = None, rear_vehicle: Vehicle = None
    ) -> float:
        """Mirrors ``IDMVehicle.acceleration``; ``np.power`` memoised, ``np.clip`` -> ``min(max())``.

        While the road is frozen (``FastRoad.act``) the result is memoised per (class, ego, front, ego's
        target speed): a vehicle's own IDM and the MOBIL checks of its neighbours ask for the same pairs, and
        nothing the result reads (positions, speeds, lanes, the class's IDM constants) changes until step().
        """
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        memo = getattr(self.road, "_accelerations", None)
        if memo is None:
            return self._acceleration(ego_vehicle, front_vehicle, ego_target_speed)
        key = (type(self), id(ego_vehicle), id(front_vehicle) if front_vehicle else None, ego_target_speed)
        value = memo.get(key)
        if value is None:
            value = memo[key] = self._acceleration(ego_vehicle, front_vehicle, ego_target_speed)
        return value

    def _acceleration(self, ego_vehicle: Vehicle, front_vehicle: Vehicle | None, ego_target_speed: float) -> float:
        """``IDMVehicle.acceleration`` from its second line on."""
        lane = ego_vehicle.lane
        if lane and lane.speed_limit is not None:
            ego_target_speed = min(max(ego_target_speed, 0), lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - _power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA)
        )
        if front_vehicle:  # lane_distance(ego_vehicle, front_vehicle), inlined
            d = local_coordinates(lane, front_vehicle.position)[0] - local_coordinates(lane, ego_vehicle.position)[0]
            acceleration -= self.COMFORT_ACC_MAX * _power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2
            )
        return acceleration

    def desired_gap(self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True) -> float:
        """Mirrors ``IDMVehicle.desired_gap``; the velocity arrays are cached while the road is frozen."""
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        if projected:
            road = self.road
            ego_direction, ego_velocity = _kinematics(road, ego_vehicle)
            dv = float(np.dot(ego_velocity - _kinematics(road, front_vehicle)[1], ego_direction))
        else:
            dv = ego_vehicle.speed - front_vehicle.speed
        speed = ego_vehicle.speed
        return self.DISTANCE_WANTED + speed * self.TIME_WANTED + speed * dv / (2 * math.sqrt(ab))

    # ------------------------------------------------------------------ MOBIL
    def change_lane_policy(self) -> None:
        """Mirrors ``IDMVehicle.change_lane_policy`` (Python lane coordinates, ``abs`` for ``np.abs``)."""
        lane_index, target_lane_index = self.lane_index, self.target_lane_index
        if lane_index != target_lane_index:
            if lane_index[:2] == target_lane_index[:2]:
                for v in self.road.vehicles:
                    if (
                        v is not self
                        and v.lane_index != target_lane_index
                        and isinstance(v, ControlledVehicle)
                        and v.target_lane_index == target_lane_index
                    ):
                        d = lane_distance(self, v)
                        d_star = self.desired_gap(self, v)
                        if 0 < d < d_star:
                            self.target_lane_index = lane_index
                            break
            return
        if not utils.do_every(self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0
        network = self.road.network
        for candidate in network.side_lanes(lane_index):
            if not _is_reachable_from(network.get_lane(candidate), self.position):
                continue
            if abs(self.speed) < 1:
                continue
            if self.mobil(candidate):
                self.target_lane_index = candidate

    # ------------------------------------------------------------------ kinematics
    def step(self, dt: float) -> None:
        """Mirrors ``IDMVehicle.step`` + ``Vehicle.step`` on Python floats; the position array is updated in place."""
        self.timer += dt
        self.clip_actions()
        self._move(dt, _atan(1 / 2 * _tan(self.action["steering"])))

    def _move(self, dt: float, beta: float, update: bool = True) -> None:
        """The rest of ``step`` once the slip angle ``beta`` is known (``FastRoad.step`` batches it, and with
        ``update=False`` also the lane lookup of ``on_state_update``)."""
        action = self.action
        speed, heading = self.speed, self.heading
        vx, vy = speed * _cos(heading + beta), speed * _sin(heading + beta)  # v = speed * [cos, sin]
        position = self.position
        px, py = position.tolist()
        px, py = px + vx * dt, py + vy * dt  # position += v * dt
        if self.impact is not None:
            ix, iy = np.asarray(self.impact, dtype=float).tolist()
            px, py = px + ix, py + iy
            self.crashed = True
            self.impact = None
        position[0], position[1] = px, py
        self.heading = heading + speed * _sin(beta) / (self.LENGTH / 2) * dt
        self.speed = speed + action["acceleration"] * dt
        if update:
            self.on_state_update()


def batch_steering(vehicles: list[_FastIDM]) -> list[float]:
    """``[v.steering_control(v.target_lane_index) for v in vehicles]`` with the four transcendental calls made
    once over all vehicles: numpy's array call gives every element the bits of its scalar call (checked on
    this machine's SVML: arcsin, arctan, tan at lengths 1-200), the rest is ``steering_control`` line by line."""
    first, second, future = [], [], []
    for v in vehicles:
        target_lane = v.road.network.get_lane(v.target_lane_index)
        s, lateral = local_coordinates(target_lane, v.position)
        speed = v.speed
        future.append(target_lane.heading_at(s + speed * v.TAU_PURSUIT))
        first.append(min(max(-v.KP_LATERAL * lateral / utils.not_zero(speed), -1), 1))
    heading_commands = np.arcsin(np.array(first, dtype=float)).tolist()
    for v, lane_future_heading, heading_command in zip(vehicles, future, heading_commands, strict=True):
        heading_ref = lane_future_heading + min(max(heading_command, -np.pi / 4), np.pi / 4)
        heading_rate_command = v.KP_HEADING * (((heading_ref - v.heading + np.pi) % _TWO_PI) - np.pi)
        second.append(min(max(v.LENGTH / 2 / utils.not_zero(v.speed) * heading_rate_command, -1), 1))
    steering = np.arctan(2 * np.tan(np.arcsin(np.array(second, dtype=float)))).tolist()
    return [
        float(min(max(a, -v.MAX_STEERING_ANGLE), v.MAX_STEERING_ANGLE)) for v, a in zip(vehicles, steering, strict=True)
    ]


def batch_slip(steering: list[float]) -> list[float]:
    """``[atan(1 / 2 * tan(x)) for x in steering]`` (the kinematic step's slip angle), one array call each."""
    return np.arctan(1 / 2 * np.tan(np.array(steering, dtype=float))).tolist()


def _is_reachable_from(lane: AbstractLane, position: np.ndarray) -> bool:
    """``AbstractLane.is_reachable_from`` (stock's unless the lane type overrides it)."""
    if type(lane).is_reachable_from is not AbstractLane.is_reachable_from:
        return lane.is_reachable_from(position)
    if lane.forbidden:
        return False
    longitudinal, lateral = local_coordinates(lane, position)
    return abs(lateral) <= 2 * lane.width_at(longitudinal) and 0 <= longitudinal < lane.length + lane.VEHICLE_LENGTH


class FastIDMVehicle(_FastIDM):
    """``IDMVehicle`` (the traffic) with its per-sub-step methods on Python floats; identical trajectories."""

    def act(self, action: dict | str = None) -> None:
        """Mirrors ``IDMVehicle.act``; ``np.clip`` on scalars -> ``min(max())``."""
        if self.crashed:
            return
        acceleration = self.longitudinal_act()
        self.set_action(self.steering_control(self.target_lane_index), acceleration)

    def set_action(self, steering: float, acceleration: float) -> None:
        """The end of ``act``: the action from ``steering_control``'s value and ``longitudinal_act``'s."""
        steering = min(max(steering, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE)
        self.action = {"steering": steering, "acceleration": acceleration}  # Vehicle.act (a non-empty dict)

    def longitudinal_act(self) -> float:
        """``act`` up to the steering: route, lane change, IDM acceleration (clipped). Steering only reads what
        this sets and nothing reads the steering during ``Road.act``, so it may be computed afterwards."""
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        road = self.road
        front_vehicle, rear_vehicle = road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(self, front_vehicle, rear_vehicle)
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(self, front_vehicle, rear_vehicle))
        return min(max(acceleration, -self.ACC_MAX), self.ACC_MAX)


class FastEgoVehicle(_FastIDM, EgoVehicle):
    """``EgoVehicle`` on the fast engine (``EgoVehicle.__new__`` picks it): the same float arithmetic."""

    def act(self, action: dict | str | None = None) -> None:
        """Mirrors ``EgoVehicle.act``; ``np.clip`` on scalars -> ``min(max())``."""
        if self.crashed:
            return
        acceleration = self.longitudinal_act()
        self.set_action(self.steering_control(self.target_lane_index), acceleration)

    def longitudinal_act(self) -> float:
        """``act`` up to the steering (see ``FastIDMVehicle.longitudinal_act``)."""
        self.follow_road()
        if self.longitudinal == "idm":
            acc = self.acceleration(ego_vehicle=self, front_vehicle=self._leader(self.lane_index))
            if self.lane_index != self.target_lane_index:
                acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=self._leader(self.target_lane_index)))
        else:
            acc = self.speed_control(self.target_speed)
        return float(min(max(acc, -self.ACC_MAX), self.ACC_MAX))

    def set_action(self, steering: float, acceleration: float) -> None:
        max_steering = self.MAX_STEERING_ANGLE
        Vehicle.act(
            self, {"steering": float(min(max(steering, -max_steering), max_steering)), "acceleration": acceleration}
        )
