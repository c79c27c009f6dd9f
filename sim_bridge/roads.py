"""Road networks of the scenarios and their layout facts (which lane is which column, where the ramp is).

All main lanes are straight along +x, so world x is every vehicle's longitudinal coordinate; lane i of the
main road is "column" i (0 = leftmost). The ramp and the acceleration lane share column ``lanes_count``, to the
right of the main road.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, LineType, SineLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

from msg_spec.observation import LANE_WIDTH as WIDTH  # the observation's lane width has its home there

SPEED_LIMIT = 40.0  # [m/s] every lane (highway-env MAX_SPEED): IDM caps target speeds at the lane's limit
RAMP_AMPLITUDE = 3.25  # [m] the sine ramp rises 2 * amplitude, as in highway-env's merge-v0

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE


@dataclass
class Layout:
    network: RoadNetwork
    lanes_count: int
    x_start: float
    x_end: float
    columns: dict[LaneIndex, int]  # lane index -> column
    ramp_lanes: frozenset[LaneIndex] = frozenset()  # ramp + acceleration lane
    blind_roads: frozenset[tuple[str, str]] = frozenset()  # roads from which main-road traffic is hidden
    merge_start: float = np.inf  # x of the acceleration lane
    merge_end: float = np.inf
    success_x: float = np.inf  # the ego has completed the task past this x

    def right_edge(self, x: float, column: int) -> float:
        """World y of the right boundary of the carriageway (with the acceleration lane where it exists)."""
        main = (self.lanes_count - 0.5) * WIDTH
        if column >= self.lanes_count or self.merge_start <= x <= self.merge_end:
            return main + WIDTH
        return main


def highway(lanes: int, length: float = 10_000.0) -> Layout:
    net = RoadNetwork.straight_road_network(lanes, length=length, speed_limit=SPEED_LIMIT)
    return Layout(
        network=net,
        lanes_count=lanes,
        x_start=0.0,
        x_end=length,
        columns={("0", "1", i): i for i in range(lanes)},
    )


TAIL = 1500.0  # [m] of road past the success line: episodes run for a fixed time, at up to 40 m/s


def merge(lanes: int, before: float, ramp: float, merge_length: float, after: float) -> Layout:
    """Main road a-b-c-d; the ramp k-b (sine, ``ramp`` long) joins at b; acceleration lane b-c; then c-d."""
    x1, x2 = before, before + merge_length
    x3 = x2 + after + TAIL
    net = RoadNetwork()
    for i in range(lanes):
        y = i * WIDTH
        left = C if i == 0 else S
        last = i == lanes - 1
        for (a, b), (xa, xb) in zip((("a", "b"), ("b", "c"), ("c", "d")), ((0, x1), (x1, x2), (x2, x3)), strict=True):
            right = (S if (a, b) == ("b", "c") else C) if last else N
            lane = StraightLane([xa, y], [xb, y], line_types=(left, right), speed_limit=SPEED_LIMIT)
            net.add_lane(a, b, lane)
    y_merge = lanes * WIDTH
    ramp_lane: AbstractLane = SineLane(
        [x1 - ramp, y_merge + RAMP_AMPLITUDE],
        [x1, y_merge + RAMP_AMPLITUDE],
        RAMP_AMPLITUDE,
        2 * np.pi / (2 * ramp),
        np.pi / 2,
        line_types=(C, C),
        forbidden=True,
        speed_limit=SPEED_LIMIT,
    )
    accel = StraightLane([x1, y_merge], [x2, y_merge], line_types=(N, C), forbidden=True, speed_limit=SPEED_LIMIT)
    net.add_lane("k", "b", ramp_lane)
    net.add_lane("b", "c", accel)
    columns = {(a, b, i): i for a, b in (("a", "b"), ("b", "c"), ("c", "d")) for i in range(lanes)}
    columns[("k", "b", 0)] = lanes
    columns[("b", "c", lanes)] = lanes
    return Layout(
        network=net,
        lanes_count=lanes,
        x_start=0.0,
        x_end=x3,
        columns=columns,
        ramp_lanes=frozenset({("k", "b", 0), ("b", "c", lanes)}),
        blind_roads=frozenset({("k", "b")}),
        merge_start=x1,
        merge_end=x2,
        success_x=x2 + after,
    )
