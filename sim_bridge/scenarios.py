"""The three tasks of paper §4.1: lane change, main-road yielding, on-ramp merging."""

from __future__ import annotations

import numpy as np

from sim_bridge.base import AgrlEnv
from sim_bridge.roads import WIDTH, highway, merge
from sim_bridge.vehicles import RampVehicle

RAMP = ("k", "b", 0)


class LaneChangeEnv(AgrlEnv):
    """Four-lane highway whose lanes differ in speed; the ego (IDM speed) only chooses lanes, 200 s."""

    scenario = "lane-change"
    n_actions = 3

    def _reset(self) -> None:
        cfg = self.config
        lanes = int(cfg["lanes_count"])
        self._build_road(highway(lanes))
        lane = int(self.np_random.integers(lanes))
        ego = self._make_ego(np.array([cfg["traffic_window"][0] + 50.0, lane * WIDTH]), float(cfg["ego_speed"]))
        self.traffic.populate(ego, lane)


class _MergeAreaEnv(AgrlEnv):
    def _build(self) -> None:
        cfg = self.config
        self._build_road(
            merge(
                int(cfg["lanes_count"]),
                float(cfg["before_length"]),
                float(cfg["ramp_length"]),
                float(cfg["merge_length"]),
                float(cfg["after_length"]),
            )
        )

    def _goal_reached(self) -> bool:
        return bool(self.vehicle.position[0] >= self.layout.success_x and self._merged())

    def _merged(self) -> bool:
        return self.layout.columns.get(self.vehicle.lane_index, 0) < self.layout.lanes_count


class YieldingEnv(_MergeAreaEnv):
    """The ego drives on the main road toward a ramp vehicle that merges blind; success: past the merge area."""

    scenario = "yielding"
    with_ramp = True

    def _reset(self) -> None:
        cfg = self.config
        self._build()
        layout = self.layout
        ramp_lane = self.road.network.get_lane(RAMP)
        s = float(self.np_random.uniform(0.0, 10.0))
        v_ramp = float(self.np_random.uniform(*cfg["ramp_speed"]))
        ramp = RampVehicle(
            self.road,
            ramp_lane.position(s, 0.0),
            ramp_lane.heading_at(s),
            v_ramp,
            target_speed=float(cfg["ramp_target_speed"]),
            blind_roads=layout.blind_roads,
            visible_lanes=layout.ramp_lanes,
        )
        ramp.LANE_CHANGE_MAX_BRAKING_IMPOSED = float(cfg["ramp_max_braking_imposed"])
        self.ramp_vehicle = ramp
        # Start the ego (rightmost lane) where it meets the ramp vehicle soon after the acceleration lane begins.
        v_ego = float(cfg["ego_speed"])
        t_meet = (cfg["ramp_length"] - s) / v_ramp + 1.0
        x_ego = layout.merge_start + 20.0 - v_ego * t_meet + float(self.np_random.uniform(*cfg["conflict_offset"]))
        lane = layout.lanes_count - 1
        ego = self._make_ego(np.array([max(x_ego, 10.0), lane * WIDTH]), v_ego)
        self.road.vehicles.append(ramp)
        self.traffic.populate(ego, lane)

    def _goal_reached(self) -> bool:
        return bool(self.vehicle.position[0] >= self.layout.success_x)

    def _merging_speed(self) -> float | None:
        ramp = self.ramp_vehicle
        return float(ramp.speed) if ramp.lane_index in self.layout.ramp_lanes else None


class MergingEnv(_MergeAreaEnv):
    """The ego starts on the ramp and must merge before the acceleration lane ends (else: failure)."""

    scenario = "merging"

    def _reset(self) -> None:
        cfg = self.config
        self._build()
        ramp_lane = self.road.network.get_lane(RAMP)
        s = float(self.np_random.uniform(0.0, 10.0))
        ego = self._make_ego(ramp_lane.position(s, 0.0), float(cfg["ego_speed"]), ramp_lane.heading_at(s))
        self.traffic.populate(ego, -1)

    def _ramp_in_main_slots(self) -> bool:
        return True

    def _frame_failed(self) -> bool:
        ego = self.vehicle
        front = ego.position[0] + ego.LENGTH / 2
        return bool(front >= self.layout.merge_end and not self._merged())
