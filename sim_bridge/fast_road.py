"""An indexed drop-in for highway-env's ``Road``: same results, neighbour search and collisions in about N log N.

Stock ``Road.neighbour_vehicles`` projects every vehicle and object onto the queried lane (IDM and MOBIL ask
several times per vehicle per sub-step), and ``Road.step`` runs the collision test on all pairs. ``FastRoad``:

- during ``act()`` (when no vehicle moves) keeps, per lane, the entities that are on it sorted by their
  longitudinal coordinate; a query is then a binary search plus a walk over ties. Entities are found for a lane
  with a vectorised, slightly widened version of the lane geometry, and then confirmed with the lane's own
  ``local_coordinates`` / ``on_lane``, so every coordinate that decides a result is the one stock computes;
- in ``step()`` sends only the pairs that pass a vectorised, slightly widened version of stock's spherical
  pre-check to ``handle_collisions``, in stock's pair order (the impact of a vehicle is the last pair's).

Anything outside those windows or off the known lane types falls back to the stock code, so results are equal
to stock's (the equivalence test compares whole episodes). No random numbers are drawn here.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

from sim_bridge.fast_vehicles import (
    _TWO_PI,
    FastEgoVehicle,
    FastIDMVehicle,
    _axis_geometry,
    _FastIDM,
    batch_slip,
    batch_steering,
    local_coordinates,
)

# Widening of the vectorised filters [m]. Vectorised and scalar numpy round differently by a few ulps
# (~1e-12 m here); this only lets a few more entities through to the exact check.
_TOL = 1e-6
_STOCK_COLLISIONS = RoadObject.handle_collisions
_STOCK_IS_COLLIDING = RoadObject._is_colliding
_STOCK_ON_LANE = AbstractLane.on_lane
_STOCK_STATE_UPDATE = Vehicle.on_state_update


class FastRoadNetwork(RoadNetwork):
    """``RoadNetwork`` whose ``get_closest_lane_index`` (every vehicle, every sub-step) is cheaper, same answers.

    Straight, axis-aligned lanes (every main lane here): stock's ``distance_with_heading`` evaluated on Python
    floats with the same operations (exact, see ``sim_bridge.fast_vehicles``). Other lanes: stock's method, but
    skipped when a lower bound of their distance (their lateral offset plus end overshoot, minus a tolerance;
    ``distance_with_heading`` only adds non-negative terms to it) already exceeds the best distance. Ties go to
    the first lane in graph order, like stock's argmin.
    """

    def _flat_lanes(self) -> list[tuple[int, LaneIndex, AbstractLane, tuple | None]]:
        """(rank in graph order, index, lane, axis geometry or None) of every lane; rebuilt when lanes change."""
        key = (id(self.graph), self.__dict__.get("_fast_version", 0))
        cached = self.__dict__.get("_fast_lanes")
        if cached is None or cached[0] != key:
            flat = [
                (_from, _to, _id, lane)
                for _from, to_dict in self.graph.items()
                for _to, lanes in to_dict.items()
                for _id, lane in enumerate(lanes)
            ]
            cached = self.__dict__["_fast_lanes"] = (
                key,
                [
                    (rank, (_from, _to, _id), lane, _axis_geometry(lane))
                    for rank, (_from, _to, _id, lane) in enumerate(flat)
                ],
            )
        return cached[1]

    def closest_lane_indices(self, positions: np.ndarray, headings: np.ndarray) -> list[LaneIndex] | None:
        """``get_closest_lane_index`` of each row (positions [N, 2], headings [N]) in array arithmetic, or None
        unless every lane is axis-aligned straight and every value finite (then ask per position).

        The same IEEE operations as the per-position path, element by element (numpy's ``remainder`` is the
        one stock's ``wrap_to_pi`` uses), and ``argmin`` keeps the first of equal distances, like stock's.
        """
        table = self._axis_table()
        if table is None or not (np.isfinite(positions).all() and np.isfinite(headings).all()):
            return None
        indexes, sx, sy, d0, d1, l0, l1, length, heading = table
        dx, dy = positions[:, :1] - sx, positions[:, 1:] - sy
        s = dx * d0 + dy * d1
        distance = np.abs(dx * l0 + dy * l1) + np.maximum(s - length, 0) + np.maximum(0 - s, 0)
        distance = distance + 1.0 * np.abs(((headings[:, None] - heading + np.pi) % _TWO_PI) - np.pi)
        return [indexes[k] for k in np.argmin(distance, axis=1).tolist()]

    def _axis_table(self) -> tuple | None:
        """(indexes, then one [L] array per axis-geometry field) of the lanes in graph order, or None."""
        lanes = self._flat_lanes()
        cached = self.__dict__.get("_fast_axis_table")
        if cached is not None and cached[0] is lanes:
            return cached[1]
        table = None
        if lanes and all(g is not None for *_, g in lanes):
            columns = np.array([g for *_, g in lanes], dtype=float).T
            table = ([index for _, index, _, _ in lanes], *columns)
        self.__dict__["_fast_axis_table"] = (lanes, table)
        return table

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        super().add_lane(_from, _to, lane)
        self.__dict__["_fast_version"] = self.__dict__.get("_fast_version", 0) + 1

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        px, py = position.tolist()
        if not (math.isfinite(px) and math.isfinite(py)) or (heading is not None and not math.isfinite(heading)):
            return super().get_closest_lane_index(position, heading)
        best_distance, best_rank, best_index = math.inf, -1, None
        others = []
        for rank, index, lane, g in self._flat_lanes():
            if g is None:
                others.append((rank, index, lane))
                continue
            # AbstractLane.distance_with_heading with StraightLane.local_coordinates / heading_at, on floats.
            dx, dy = px - g[0], py - g[1]
            r = abs(dx * g[4] + dy * g[5])
            if r > best_distance:  # the distance is |r| plus non-negative terms: this lane cannot win
                continue
            s = dx * g[2] + dy * g[3]
            distance = r + max(s - g[6], 0) + max(0 - s, 0)
            if heading is not None:
                distance = distance + 1.0 * abs(((heading - g[7] + np.pi) % _TWO_PI) - np.pi)
            if distance < best_distance:  # lanes come in graph order: the first of equal distances stays
                best_distance, best_rank, best_index = distance, rank, index
            elif distance != distance:  # NaN: let stock's argmin decide
                return super().get_closest_lane_index(position, heading)
        for rank, index, lane in others:
            if _lateral_lower_bound(lane, px, py) > best_distance:
                continue
            distance = lane.distance_with_heading(position, heading)
            if distance < best_distance or (distance == best_distance and rank < best_rank):
                best_distance, best_rank, best_index = distance, rank, index
            elif distance != distance:
                return super().get_closest_lane_index(position, heading)
        if best_index is None:
            return super().get_closest_lane_index(position, heading)
        return best_index


_LANE_PARAMS: dict[int, tuple[AbstractLane, float, float, float, float, float, float]] = {}


def _lateral_lower_bound(lane: AbstractLane, px: float, py: float) -> float:
    """A value never above ``lane.distance((px, py))``, hence below its distance_with_heading (0 if unknown type)."""
    kind = type(lane)
    if kind is not StraightLane and kind is not SineLane:
        return 0.0
    params = _LANE_PARAMS.get(id(lane))
    if params is None or params[0] is not lane:
        amplitude = abs(float(lane.amplitude)) if kind is SineLane else 0.0
        params = (
            lane,
            float(lane.start[0]),
            float(lane.start[1]),
            float(lane.direction[0]),
            float(lane.direction[1]),
            float(lane.length),
            amplitude,
        )
        if len(_LANE_PARAMS) > 10_000:  # roads come and go with episodes; keep the cache bounded
            _LANE_PARAMS.clear()
        _LANE_PARAMS[id(lane)] = params
    _, sx, sy, dx, dy, length, amplitude = params
    s = (px - sx) * dx + (py - sy) * dy
    lateral = abs((px - sx) * -dy + (py - sy) * dx)  # direction_lateral = (-dy, dx)
    # distance = |lateral| + (overshoot past either end); |sine lateral| >= |straight lateral| - amplitude.
    # _TOL covers the different rounding of this Python arithmetic.
    return lateral - amplitude + max(s - length, 0.0) + max(-s, 0.0) - _TOL * (1 + abs(px) + abs(py))


class _LaneEntry:
    """Entities confirmed on one lane: exact longitudinal coordinates, sorted by (s, -order)."""

    __slots__ = ("s", "order", "members")

    def __init__(self, s: list[float], order: list[int]) -> None:
        self.s = s
        self.order = order
        self.members = dict(zip(order, s, strict=True))  # order -> s: membership, and the s stock would compute for it


_SPLIT_ACT: dict[type, bool] = {}
_SPLIT_STEP: dict[type, bool] = {}


def _splits_act(kind: type) -> bool:
    """Whether ``kind.act`` is the fast vehicles' own (longitudinal part, then ``steering_control``)."""
    value = _SPLIT_ACT.get(kind)
    if value is None:
        value = _SPLIT_ACT[kind] = (
            issubclass(kind, _FastIDM)
            and kind.act in (FastIDMVehicle.act, FastEgoVehicle.act)
            and kind.steering_control is _FastIDM.steering_control
            and kind.set_action in (FastIDMVehicle.set_action, FastEgoVehicle.set_action)
            and kind.longitudinal_act in (FastIDMVehicle.longitudinal_act, FastEgoVehicle.longitudinal_act)
        )
    return value


def _splits_step(kind: type) -> bool:
    """Whether ``kind.step`` is ``_FastIDM.step`` (timer, clip_actions, slip angle, ``_move``)."""
    value = _SPLIT_STEP.get(kind)
    if value is None:
        value = _SPLIT_STEP[kind] = issubclass(kind, _FastIDM) and kind.step is _FastIDM.step
    return value


class FastRoad(Road):
    """``Road`` with indexed neighbour search and a broad phase for collisions; same constructor, same results."""

    # Set only while act() runs (positions are frozen then). Class-level defaults keep the constructor stock's
    # and let an existing Road be switched with ``road.__class__ = FastRoad``.
    fast_vehicles = True  # EgoVehicle on this road is sim_bridge.fast_vehicles.FastEgoVehicle
    _entities: list[RoadObject] | None = None
    _positions: np.ndarray | None = None
    _order: dict[int, int]  # id(entity) -> its index in _entities (stock's iteration order)
    _lanes: dict[int, _LaneEntry]
    _offsets: dict[LaneIndex, list[tuple[AbstractLane, float]]]
    _kinematics: dict[int, tuple[np.ndarray, np.ndarray]] | None = None  # id -> (direction, velocity), in act()
    _accelerations: dict[tuple, float] | None = None  # IDM results memoised in act() (fast_vehicles.acceleration)

    def _use_fast_network(self) -> None:
        # Vehicles find their lane through road.network every sub-step: switch a plain RoadNetwork to the
        # equivalent FastRoadNetwork (same data, same answers). Checked per sub-step, as scenes may swap networks.
        if type(self.network) is RoadNetwork:
            self.network.__class__ = FastRoadNetwork

    # ------------------------------------------------------------------ act / neighbours
    def act(self) -> None:
        """Decide every vehicle's action with a neighbour index that is valid for this sub-step."""
        # Vehicle.act only stores commands and targets; nothing moves until step(), so one snapshot serves
        # every query made while the vehicles decide.
        with self.indexed():
            # Road.act in stock's order, except that the fast vehicles' steering (which only reads the vehicle's
            # own frozen state and target lane, and which nothing reads before step()) is computed for all of
            # them at the end, with its transcendental functions over arrays.
            deferred: list[tuple[_FastIDM, float]] = []
            for vehicle in self.vehicles:
                if _splits_act(type(vehicle)):
                    if not vehicle.crashed:
                        deferred.append((vehicle, vehicle.longitudinal_act()))
                else:
                    vehicle.act()
            steering = batch_steering([v for v, _ in deferred])
            for (vehicle, acceleration), angle in zip(deferred, steering, strict=True):
                vehicle.set_action(angle, acceleration)

    @contextmanager
    def indexed(self) -> Iterator[None]:
        """Answer ``neighbour_vehicles`` from a snapshot while in this block; nothing may move meanwhile."""
        self._use_fast_network()
        self._entities = [e for e in self.vehicles + self.objects if not isinstance(e, Landmark)]
        self._positions = np.array([e.position for e in self._entities], dtype=float).reshape(-1, 2)
        self._order = {id(e): k for k, e in enumerate(self._entities)}
        self._lanes = {}
        self._offsets = {}
        self._kinematics = {}
        self._accelerations = {}
        try:
            yield
        finally:
            self._entities = self._positions = self._kinematics = self._accelerations = None
            self._order, self._lanes, self._offsets = {}, {}, {}

    def neighbour_vehicles(
        self, vehicle: Vehicle, lane_index: LaneIndex = None
    ) -> tuple[Vehicle | None, Vehicle | None]:
        """Nearest entity ahead and behind ``vehicle`` on a lane: stock semantics, indexed inside ``act()``."""
        if self._entities is None or (lane_index is not None and not isinstance(lane_index, tuple)):
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        lanes_offsets = self._lanes_offsets(lane_index, lane)
        # If the vehicle is on that lane, the index already holds the s that stock computes for it.
        own = self._lane_entry(lane)
        s = own.members.get(self._order.get(id(vehicle), -1))
        if s is None:
            s = local_coordinates(lane, vehicle.position)[0]

        best_front: tuple[float, int] | None = None  # (s_v, order): min s_v >= s, ties -> largest order
        best_rear: tuple[float, int] | None = None  # max s_v < s, ties -> smallest order
        earlier: list[set[int]] = []
        for search_lane, offset in lanes_offsets:
            entry = own if search_lane is lane else self._lane_entry(search_lane)
            front = self._walk(entry, s, offset, vehicle, earlier, ahead=True)
            rear = self._walk(entry, s, offset, vehicle, earlier, ahead=False)
            # Both tie-breaks of stock's loop order in one key: front minimises (s, -order), rear maximises it.
            if front is not None and (best_front is None or (front[0], -front[1]) < (best_front[0], -best_front[1])):
                best_front = front
            if rear is not None and (best_rear is None or (rear[0], -rear[1]) > (best_rear[0], -best_rear[1])):
                best_rear = rear
            earlier.append(entry.members)
        entities = self._entities
        return (
            entities[best_front[1]] if best_front else None,
            entities[best_rear[1]] if best_rear else None,
        )

    def _walk(
        self, entry: _LaneEntry, s: float, offset: float, vehicle: RoadObject, earlier: list[set[int]], ahead: bool
    ) -> tuple[float, int] | None:
        """Best (s_v + offset, order) on one lane ahead of (>= s) or behind (< s) the vehicle, or None.

        Skips the vehicle itself and entities that an earlier lane of the search already claimed (stock
        matches each entity on the first lane it is on). Adding the offset may merge distinct s values, so
        the whole group equal to the first valid value is scanned for stock's tie-break.
        """
        values, orders, entities = entry.s, entry.order, self._entities
        n = len(values)
        i = bisect_left(values, s, key=lambda x: x + offset) if offset else bisect_left(values, s)
        step = 1 if ahead else -1
        if not ahead:
            i -= 1
        best: tuple[float, int] | None = None
        while 0 <= i < n:
            order = orders[i]
            if entities[order] is not vehicle and not (earlier and any(order in claimed for claimed in earlier)):
                value = values[i] + offset
                if best is None:
                    best = (value, order)
                elif value != best[0]:
                    break
                elif (ahead and order > best[1]) or (not ahead and order < best[1]):
                    best = (value, order)
            i += step
        return best

    def _lanes_offsets(self, lane_index: LaneIndex, lane: AbstractLane) -> list[tuple[AbstractLane, float]]:
        """The lanes stock searches for this lane index, in stock's order, with their longitudinal offsets."""
        cached = self._offsets.get(lane_index)
        if cached is not None:
            return cached
        lanes_offsets: list[tuple[AbstractLane, float]] = [(lane, 0)]
        if self.neighbour_vehicles_connected_lanes:  # same construction as Road.neighbour_vehicles
            _from, _to, _id = lane_index
            for next_lanes in self.network.graph.get(_to, {}).values():
                if _id < len(next_lanes):
                    lanes_offsets.append((next_lanes[_id], lane.length))
                elif next_lanes:
                    lanes_offsets.append((next_lanes[0], lane.length))
            for to_dict in self.network.graph.values():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    if _id < len(prev_lanes):
                        prev_lane = prev_lanes[_id]
                    elif prev_lanes:
                        prev_lane = prev_lanes[0]
                    else:
                        continue
                    lanes_offsets.append((prev_lane, -prev_lane.length))
        self._offsets[lane_index] = lanes_offsets
        return lanes_offsets

    def _lane_entry(self, lane: AbstractLane) -> _LaneEntry:
        """Entities on ``lane`` (stock's ``on_lane`` with margin 1), built once per sub-step."""
        entry = self._lanes.get(id(lane))
        if entry is not None:
            return entry
        entities = self._entities
        candidates = self._candidates(lane)
        found: list[tuple[float, int]] = []
        stock_on_lane = type(lane).on_lane is _STOCK_ON_LANE
        for order in candidates:
            position = entities[order].position
            s_v, lat_v = local_coordinates(lane, position)
            if stock_on_lane:  # AbstractLane.on_lane(position, s_v, lat_v, margin=1) on Python floats
                on = (
                    abs(lat_v) <= lane.width_at(s_v) / 2 + 1
                    and -lane.VEHICLE_LENGTH <= s_v < lane.length + lane.VEHICLE_LENGTH
                )
            else:
                on = lane.on_lane(position, s_v, lat_v, margin=1)
            if on:
                found.append((s_v, -order))
        found.sort()
        entry = _LaneEntry([s for s, _ in found], [-neg for _, neg in found])
        self._lanes[id(lane)] = entry
        return entry

    def _candidates(self, lane: AbstractLane) -> np.ndarray | range:
        """Indices of entities that may be on ``lane``: a widened vectorised ``on_lane`` for known lane types."""
        p = self._positions
        kind = type(lane)
        if len(p) == 0 or type(lane).on_lane is not _STOCK_ON_LANE:
            return range(len(p))
        if kind is StraightLane or kind is SineLane:
            dx, dy = p[:, 0] - lane.start[0], p[:, 1] - lane.start[1]
            s = dx * lane.direction[0] + dy * lane.direction[1]
            lat = dx * lane.direction_lateral[0] + dy * lane.direction_lateral[1]
            if kind is SineLane:
                lat = lat - lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
            s_ok = (s >= -lane.VEHICLE_LENGTH - _TOL) & (s < lane.length + lane.VEHICLE_LENGTH + _TOL)
        elif kind is CircularLane:
            delta = p - lane.center
            lat = lane.direction * (lane.radius - np.hypot(delta[:, 0], delta[:, 1]))
            s_ok = np.ones(len(p), dtype=bool)  # the angle wraps at ±pi: leave the range to the exact check
        else:
            return range(len(p))
        width = lane.width_at(0.0)  # constant for these three lane types
        keep = s_ok & (np.abs(lat) <= width / 2 + 1 + _TOL * (1 + np.abs(lat)))
        keep |= ~np.isfinite(p).all(axis=1)  # NaN compares differently: let stock's own check decide
        return np.flatnonzero(keep).tolist()

    # ------------------------------------------------------------------ step / collisions
    def step(self, dt: float) -> None:
        """Move every vehicle, then run stock's collision test on the pairs that the broad phase keeps."""
        self._use_fast_network()
        # Vehicle.step in stock's order; each reads only its own state, so the fast vehicles' slip angles can
        # be computed first, over arrays (same bits per element), after their timer and action clipping.
        batched = [v for v in self.vehicles if _splits_step(type(v))]
        for vehicle in batched:
            vehicle.timer += dt
            vehicle.clip_actions()
        slip = dict(zip(map(id, batched), batch_slip([v.action["steering"] for v in batched]), strict=True))
        network = self.network
        # and their lane lookups (on_state_update reads only the vehicle's own new state) over arrays, where
        # the network allows it (all lanes straight and axis-aligned)
        batch_lanes = isinstance(network, FastRoadNetwork) and network._axis_table() is not None
        moved = []
        for vehicle in self.vehicles:
            beta = slip.get(id(vehicle))
            if beta is None:
                vehicle.step(dt)
            elif batch_lanes and type(vehicle).on_state_update is _STOCK_STATE_UPDATE:
                vehicle._move(dt, beta, update=False)
                moved.append(vehicle)
            else:
                vehicle._move(dt, beta)
        if moved:
            lanes = network.closest_lane_indices(
                np.array([v.position for v in moved], dtype=float).reshape(-1, 2),
                np.array([v.heading for v in moved], dtype=float),
            )
            for k, vehicle in enumerate(moved):  # Vehicle.on_state_update with the lane found above
                vehicle.lane_index = (
                    lanes[k] if lanes is not None else network.get_closest_lane_index(vehicle.position, vehicle.heading)
                )
                vehicle.lane = network.get_lane(vehicle.lane_index)
                if self.record_history:
                    vehicle.history.appendleft(vehicle.create_from(vehicle))
        entities = self.vehicles + self.objects
        n_vehicles = len(self.vehicles)
        if len(entities) < 2 or any(
            type(e).handle_collisions is not _STOCK_COLLISIONS or type(e)._is_colliding is not _STOCK_IS_COLLIDING
            for e in entities
        ):
            return self._stock_collisions(dt)
        positions = np.array([e.position for e in entities], dtype=float).reshape(-1, 2)
        if not np.isfinite(positions).all():
            return self._stock_collisions(dt)
        half_diag = np.array([e.diagonal for e in entities], dtype=float) / 2
        reach_dt = np.array([e.speed for e in entities], dtype=float) * dt  # stock uses the first object's speed

        # Broad phase on x: sort, and for each entity take those within the largest possible threshold.
        window = 2 * half_diag.max() + max(reach_dt.max(), 0.0) + _TOL
        order = np.argsort(positions[:, 0], kind="stable")
        xs = positions[order, 0]
        ends = np.searchsorted(xs, xs + window, side="right")
        counts = ends - np.arange(len(xs)) - 1
        if counts.sum() == 0:
            return None
        a = np.repeat(np.arange(len(xs)), counts)
        b = a + 1 + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
        i, j = order[a], order[b]
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        # Stock's pre-check per pair, with the lower index as "self", widened; objects never test each other.
        threshold = half_diag[lo] + half_diag[hi] + reach_dt[lo] + _TOL * (1 + np.abs(positions[lo]).max(axis=1))
        gap = np.abs(positions[hi] - positions[lo]).max(axis=1)
        keep = (gap <= threshold) & (lo < n_vehicles)
        lo, hi = lo[keep], hi[keep]
        for k in np.lexsort((hi, lo)):  # stock's order: by first index, then second
            entities[lo[k]].handle_collisions(entities[hi[k]], dt)
        return None

    def _stock_collisions(self, dt: float) -> None:
        """Road.step's all-pairs collision loop (vehicles already stepped)."""
        for i, vehicle in enumerate(self.vehicles):
            for other in self.vehicles[i + 1 :]:
                vehicle.handle_collisions(other, dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)
