"""The two vehicle types the scenarios add to highway-env's: the ego, and the obstructed ramp vehicle."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.utils import Vector
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

LANE_LEFT, LANE_KEEP, LANE_RIGHT, ACCELERATE, DECELERATE = range(5)


class EgoVehicle(IDMVehicle):
    """The agent's vehicle: lane changes only when commanded; longitudinal by IDM or by a target speed.

    ``longitudinal="idm"`` (default): IDM toward ``target_speed``, which accelerate/decelerate move; the ego
    follows traffic, the policy picks lanes and the desired speed. ``longitudinal="speed"``: highway-env's
    proportional speed controller toward that target speed, like its ``MDPVehicle``: no car-following at all.
    """

    def __new__(cls, road: Road | None = None, *args, **kwargs) -> EgoVehicle:
        # On a FastRoad (road_engine "fast") the ego is its float-arithmetic twin, with identical results.
        if cls is EgoVehicle and getattr(road, "fast_vehicles", False):
            from sim_bridge.fast_vehicles import FastEgoVehicle

            cls = FastEgoVehicle
        return super().__new__(cls)

    def __init__(
        self,
        road: Road,
        position: Vector,
        heading: float = 0.0,
        speed: float = 0.0,
        target_speed: float | None = None,
        longitudinal: str = "idm",
        main_lanes: int = 4,
        target_speeds: tuple[float, float] = (10.0, 30.0),
        speed_step: float = 5.0,
    ) -> None:
        super().__init__(road, position, heading, speed, target_speed=target_speed, enable_lane_change=False)
        if longitudinal not in ("idm", "speed"):
            raise ValueError(f"ego_longitudinal must be 'idm' or 'speed', not {longitudinal!r}")
        self.longitudinal = longitudinal
        self.main_lanes = main_lanes  # lane ids >= this (acceleration lane) are never a lane-change target
        self.target_speeds = target_speeds
        self.speed_step = speed_step

    def command(self, action: int) -> bool:
        """Apply one decision; True when it started a lane change. Impossible lane changes do nothing."""
        if action == ACCELERATE:
            self.target_speed = min(self.target_speed + self.speed_step, self.target_speeds[1])
        elif action == DECELERATE:
            self.target_speed = max(self.target_speed - self.speed_step, self.target_speeds[0])
        elif action in (LANE_LEFT, LANE_RIGHT):
            _from, _to, _id = self.target_lane_index
            new_id = _id - 1 if action == LANE_LEFT else _id + 1
            lanes_here = len(self.road.network.graph[_from][_to])
            if not (0 <= new_id < min(lanes_here, self.main_lanes)):
                return False
            target: LaneIndex = (_from, _to, new_id)
            if not self.road.network.get_lane(target).is_reachable_from(self.position):
                return False
            self.target_lane_index = target
            return True
        return False

    def _leader(self, lane_index: LaneIndex) -> Vehicle | None:
        """IDM leader; the lane-end marker is ignored, so a merging ego that never merges fails, not waits."""
        front, _ = self.road.neighbour_vehicles(self, lane_index)
        return front if isinstance(front, Vehicle) else None

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        self.follow_road()
        steering = float(np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                                 self.MAX_STEERING_ANGLE))
        if self.longitudinal == "idm":
            acc = self.acceleration(ego_vehicle=self, front_vehicle=self._leader(self.lane_index))
            if self.lane_index != self.target_lane_index:  # changing lane: respect both lanes' leaders
                acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=self._leader(self.target_lane_index)))
        else:
            acc = self.speed_control(self.target_speed)
        Vehicle.act(self, {"steering": steering, "acceleration": float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))})


class RampVehicle(IDMVehicle):
    """IDM/MOBIL vehicle that cannot see main-road traffic while on the ramp (paper §4.1, the brown area).

    On a ``blind_roads`` road it follows only entities on ``visible_lanes`` (the ramp and the acceleration
    lane); once on the acceleration lane it is a stock IDM/MOBIL vehicle and may merge into a gap it has had
    little time to judge.
    """

    def __init__(
        self,
        road: Road,
        position: Vector,
        heading: float = 0.0,
        speed: float = 0.0,
        target_speed: float | None = None,
        blind_roads: frozenset[tuple[str, str]] = frozenset(),
        visible_lanes: frozenset[LaneIndex] = frozenset(),
    ) -> None:
        super().__init__(road, position, heading, speed, target_speed=target_speed)
        self.blind_roads = blind_roads
        self.visible_lanes = visible_lanes

    @property
    def blind(self) -> bool:
        return self.lane_index[:2] in self.blind_roads

    def visible_leader(self) -> Vehicle | None:
        """Nearest entity ahead on the ramp or acceleration lane (one pass over the road: one such vehicle)."""
        best, best_dx = None, np.inf
        for other in self.road.vehicles + self.road.objects:
            if other is self or other.lane_index not in self.visible_lanes:
                continue
            dx = other.position[0] - self.position[0]
            if 0.0 <= dx < best_dx:
                best, best_dx = other, dx
        return best

    def act(self, action: dict | str | None = None) -> None:
        if not self.blind:
            super().act()
            return
        if self.crashed:
            return
        self.follow_road()
        steering = float(np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                                 self.MAX_STEERING_ANGLE))
        acc = self.acceleration(ego_vehicle=self, front_vehicle=self.visible_leader())
        Vehicle.act(self, {"steering": steering, "acceleration": float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))})
