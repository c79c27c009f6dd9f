"""The two vehicle types the scenarios add to highway-env's: the ego, and the obstructed ramp vehicle."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.utils import Vector
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from msg_spec.topics import ACTION_NAMES

# Action indices by name from the topic contract (msg_spec), so the two cannot drift apart.
LANE_LEFT, LANE_KEEP, LANE_RIGHT, ACCELERATE, DECELERATE = (
    ACTION_NAMES.index(name) for name in ("lane_left", "lane_keep", "lane_right", "accelerate", "decelerate")
)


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
        steering = float(
            np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        )
        if self.longitudinal == "idm":
            acc = self.acceleration(ego_vehicle=self, front_vehicle=self._leader(self.lane_index))
            if self.lane_index != self.target_lane_index:  # changing lane: respect both lanes' leaders
                acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=self._leader(self.target_lane_index)))
        else:
            acc = self.speed_control(self.target_speed)
        Vehicle.act(self, {"steering": steering, "acceleration": float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))})


class RampVehicle(IDMVehicle):
    """The vehicle that merges from the ramp: blind on the ramp (paper §4.1, the brown area), then gap acceptance.

    - On a ``blind_roads`` road it follows only entities on ``visible_lanes`` (the ramp and the acceleration lane).
    - On the acceleration lane it sees the main road and merges into the first gap that costs neither it nor its
      new follower more than ``LANE_CHANGE_MAX_BRAKING_IMPOSED`` of braking: a merging driver takes any safe
      gap, it needs no speed advantage (stock MOBIL asks for one, so a ramp vehicle would rather wait at the
      lane end forever). A gap it had no time to judge from the ramp may be a tight one.
    - It brakes for the end of the acceleration lane only once that end is within its stopping distance, as a
      driver who accelerates to merge does, and it never rolls backwards while it waits there.
    After merging it is a stock IDM/MOBIL vehicle.
    """

    END_MARGIN = 5.0  # [m] beyond the comfortable stopping distance at which the lane end starts to matter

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

    @property
    def merging(self) -> bool:
        """On the ramp or the acceleration lane."""
        return self.lane_index in self.visible_lanes

    def visible_leader(self) -> RoadObject | None:
        """Nearest entity ahead on the ramp or acceleration lane; the lane end only within stopping distance."""
        stopping = self.speed**2 / (2 * -self.COMFORT_ACC_MIN) + self.END_MARGIN
        best, best_dx = None, np.inf
        for other in self.road.vehicles + self.road.objects:
            if other is self or other.lane_index not in self.visible_lanes:
                continue
            dx = other.position[0] - self.position[0]
            if 0.0 <= dx < best_dx and (isinstance(other, Vehicle) or dx <= stopping):
                best, best_dx = other, dx
        return best

    def gap_acceptable(self, lane_index: LaneIndex) -> bool:
        """Merging into ``lane_index`` brakes neither this vehicle nor its new follower beyond the bound."""
        bound = -self.LANE_CHANGE_MAX_BRAKING_IMPOSED
        leader, follower = self.road.neighbour_vehicles(self, lane_index)
        if follower is not None and self.acceleration(ego_vehicle=follower, front_vehicle=self) < bound:
            return False
        return self.acceleration(ego_vehicle=self, front_vehicle=leader) >= bound

    def merge_policy(self) -> None:
        """From the acceleration lane, at every sub-step: take the main lane to the left if the gap is safe."""
        if self.blind or self.lane_index != self.target_lane_index:
            return
        _from, _to, _id = self.lane_index
        target = (_from, _to, _id - 1)
        lanes = self.road.network.graph[_from][_to]
        if (
            0 <= target[2] < len(lanes)
            and lanes[target[2]].is_reachable_from(self.position)
            and self.gap_acceptable(target)
        ):
            self.target_lane_index = target

    def step(self, dt: float) -> None:
        # IDM brakes a standing vehicle further when its gap is short of the desired one; a driver waiting at the
        # end of the acceleration lane stands still instead of rolling backwards.
        self.action["acceleration"] = max(self.action["acceleration"], -self.speed / dt)
        super().step(dt)

    def act(self, action: dict | str | None = None) -> None:
        if not self.merging:
            super().act()
            return
        if self.crashed:
            return
        self.follow_road()
        self.merge_policy()
        steering = float(
            np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        )
        acc = self.acceleration(ego_vehicle=self, front_vehicle=self.visible_leader())
        if self.target_lane_index != self.lane_index:  # merging: mind the new leader too
            leader, _ = self.road.neighbour_vehicles(self, self.target_lane_index)
            acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=leader))
        Vehicle.act(self, {"steering": steering, "acceleration": float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))})
