"""Main-road traffic kept only in a window around the ego, at the configured density.

Cost grows with the number of vehicles (highway-env checks them in pairs), so only the window that can ever
be perceived is simulated: vehicles that drop out of it are removed, and each lane is refilled at its ends
with the same gap distribution it started with. The window reaches past the perception range, so vehicles
never appear or vanish inside it. Each lane may have its own band of desired speeds (``lane_speeds``), so that
lanes differ in speed and choosing a lane matters.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from sim_bridge.config import traffic_vehicle_class
from sim_bridge.roads import WIDTH, Layout


class Traffic:
    def __init__(self, road: Road, layout: Layout, rng: np.random.Generator, config: dict[str, Any]) -> None:
        self.road, self.layout, self.rng = road, layout, rng
        self.behind, self.ahead = config["traffic_window"]
        self.mean, self.min_gap = float(config["spacing_mean"]), float(config["spacing_min"])
        # Desired-speed band per main lane (left to right); without one every lane draws from traffic_speed.
        bands = config.get("lane_speeds")
        default = [tuple(config["traffic_speed"])] * layout.lanes_count
        self.bands = default if bands is None else [tuple(b) for b in bands]
        if len(self.bands) != layout.lanes_count:
            raise ValueError(f"lane_speeds has {len(self.bands)} bands for {layout.lanes_count} lanes")
        self.max_count = int(config["vehicles_count"])
        self.collisions = bool(config["traffic_collisions"])
        self.politeness = float(config.get("traffic_politeness", 0.0))  # MOBIL p; highway-env's default is 0
        self.vehicle_class = traffic_vehicle_class(config.get("road_engine", "stock"))  # IDM/MOBIL, same results
        self.vehicles: list[Vehicle] = []  # the ones this manager owns (never the ego or the ramp vehicle)

    def gap(self) -> float:
        """Centre-to-centre gap: at least ``spacing_min``, mean ``spacing_mean`` (shifted exponential)."""
        extra = self.mean - self.min_gap
        return self.min_gap + (self.rng.exponential(extra) if extra > 0 else 0.0)

    def _window(self, ego_x: float) -> tuple[float, float]:
        return max(ego_x - self.behind, self.layout.x_start), min(ego_x + self.ahead, self.layout.x_end - 1.0)

    def spawn(self, lane: int, x: float, speed: float | None = None) -> Vehicle | None:
        if len(self.vehicles) >= self.max_count:
            return None
        lo, hi = self.bands[lane]
        target = float(self.rng.uniform(lo, hi))
        # Main lanes are straight along +x at y = lane * WIDTH (roads.py), so this is on the lane centre.
        v = self.vehicle_class(
            self.road, np.array([x, lane * WIDTH]), speed=target if speed is None else speed, target_speed=target
        )
        v.check_collisions = self.collisions
        if self.politeness:
            v.POLITENESS = self.politeness
        self.road.vehicles.append(v)
        self.vehicles.append(v)
        return v

    def populate(self, ego: Vehicle, ego_lane: int) -> None:
        """Fill every lane of the window, leaving room around the ego."""
        lo, hi = self._window(ego.position[0])
        for lane in range(self.layout.lanes_count):
            x = lo + float(self.rng.uniform(0.0, self.mean))
            while x < hi:
                if not (lane == ego_lane and abs(x - ego.position[0]) < self.min_gap):
                    self.spawn(lane, x)
                x += self.gap()

    def maintain(self, ego: Vehicle) -> None:
        """Drop vehicles out of the window, then refill each lane at its front and back ends."""
        ego_x = ego.position[0]
        margin = 10.0
        gone = [
            v
            for v in self.vehicles
            if not (ego_x - self.behind - margin <= v.position[0] <= ego_x + self.ahead + margin)
        ]
        for v in gone:
            self.vehicles.remove(v)
            self.road.vehicles.remove(v)
        lo, hi = self._window(ego_x)
        columns = self.layout.columns
        lanes = np.array([columns.get(v.lane_index, -1) for v in self.road.vehicles])
        xs = np.array([v.position[0] for v in self.road.vehicles])
        speeds = np.array([v.speed for v in self.road.vehicles])
        for lane in range(self.layout.lanes_count):
            mask = lanes == lane
            if not mask.any():
                continue  # an empty lane stays empty until a vehicle changes into it (a rare, local event)
            order = np.flatnonzero(mask)
            front, back = order[np.argmax(xs[order])], order[np.argmin(xs[order])]
            x = xs[front] + self.gap()
            while x < hi and self.spawn(lane, x, float(speeds[front])):
                x += self.gap()
            x = xs[back] - self.gap()
            while x > lo and self.spawn(lane, x, float(speeds[back])):
                x -= self.gap()
