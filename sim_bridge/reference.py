"""Reference policies that read only the observation: ``keep``, ``random`` and a rule-based ``expert`` per scenario.

They are the yardsticks of the headroom table (docs/scenarios.md) and the reference rows of ``agrl report``: a
learned policy is worth something where it beats ``keep`` and approaches ``expert``. The experts are competent
hand-written drivers: gap acceptance with a time-to-collision margin, speed matching, and no lane change while
one is under way. They see what a learned policy sees (``observation.decode`` of the 36/42 values) and the
scenario's static config (observation ranges, number of lanes), nothing of the simulator's internals.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from msg_spec import driving
from msg_spec.observation import LANE_WIDTH as WIDTH
from msg_spec.observation import decode
from sim_bridge.observation import SLOTS
from sim_bridge.vehicles import ACCELERATE, DECELERATE, LANE_KEEP, LANE_LEFT, LANE_RIGHT

Policy = Callable[[np.ndarray], int]
POLICIES = ("keep", "random", "expert")
ROW = {slot: i for i, slot in enumerate(SLOTS)}


def make_policy(name: str, env: Any, seed: int = 0) -> Policy:
    """``keep`` (lane keep / idle), ``random`` (uniform, seeded) or the scenario's ``expert``, for ``env``."""
    base = env.unwrapped
    if name == "keep":
        return lambda obs: LANE_KEEP
    if name == "random":
        rng = np.random.default_rng(seed)
        n = int(base.action_space.n)
        return lambda obs: int(rng.integers(n))
    if name == "expert":
        return Expert(base.scenario, base.config)
    raise ValueError(f"unknown reference policy {name!r}; choose from {POLICIES}")


class Expert:
    """Gap-seeking driver: take the lane whose traffic lets it go fastest, when both gaps there are safe."""

    def __init__(self, scenario: str, config: dict[str, Any]) -> None:
        self.scenario = scenario
        self.cfg = config["observation"]
        self.lanes = int(config["lanes_count"])
        self.v_top = float(config["ego_target_speeds"][1])
        self.margin = driving.MARGIN  # [m] bumper gap at standstill
        self.headway = driving.HEADWAY  # [s] time gap to a new leader or follower, on top of the margin
        self.braking = driving.BRAKING  # [m/s2] deceleration the rear car may need to match speeds

    def __call__(self, obs: np.ndarray) -> int:
        o = decode(obs, self.cfg)
        changing = driving.changing_lane(o[0, 4], driving.lane_offset(o[0, 1]))
        on_ramp = driving.on_ramp(o[0, 1], self.lanes)
        if self.scenario == "merging" and self._lane(o) >= self.lanes and (on_ramp or not changing):
            return self._merge(o)
        if changing:
            return self._speed(o)  # a lane change is under way: finish it first
        if self.scenario == "yielding" and self._ramp_conflict(o):
            return self._yield(o)
        return self._overtake(o)

    # ---- what the observation says
    def _lane(self, o: np.ndarray) -> int:
        return driving.lane(o[0, 1])

    def _present(self, o: np.ndarray, slot: str) -> bool:
        return bool(driving.present(o[ROW[slot], 0]))

    def _gap_ok(self, o: np.ndarray, leader: str, follower: str, headway: float | None = None) -> bool:
        """Both gaps of a neighbouring lane are safe: bumper gap ≥ ``safe_gap`` to leader and follower."""
        headway = self.headway if headway is None else headway
        v, front, rear = o[0, 3], o[ROW[leader]], o[ROW[follower]]
        if self._present(o, leader) and (
            self._is_lane_end(o, leader)
            or driving.leader_gap_margin(front[1], front[3], v, headway, self.margin, self.braking) < 0
        ):
            return False
        return not (
            self._present(o, follower)
            and driving.follower_gap_margin(rear[1], rear[3], v, headway, self.margin, self.braking) < 0
        )

    def _is_lane_end(self, o: np.ndarray, slot: str) -> bool:
        row = o[ROW[slot]]
        return bool(driving.is_lane_end(row[0], o[0, 3], row[3], self.cfg["speed_range"]))

    def _lane_speed(self, o: np.ndarray, leader: str) -> float:
        """Speed the lane lets the ego drive: its perceived leader's (within the sensor range), else the top speed."""
        if not self._present(o, leader) or self._is_lane_end(o, leader):
            return self.v_top
        return min(o[0, 3] + o[ROW[leader], 3], self.v_top)

    # ---- behaviours
    def _speed(self, o: np.ndarray) -> int:
        """Target speed up to the top unless the leader is close and slower (longitudinal scenarios only)."""
        if self.scenario == "lane-change":
            return LANE_KEEP
        v = o[0, 3]
        leader = o[ROW["leader"]]
        if (
            self._present(o, "leader")
            and not self._is_lane_end(o, "leader")
            and driving.leader_gap_margin(leader[1], leader[3], v, self.headway, self.margin, self.braking) < 0
        ):
            return DECELERATE
        return ACCELERATE if v < self.v_top - 1.0 else LANE_KEEP

    def _overtake(self, o: np.ndarray) -> int:
        lane = self._lane(o)
        here = self._lane_speed(o, "leader")
        options = []
        if lane > 0 and self._gap_ok(o, "left_leader", "left_follower"):
            options.append((self._lane_speed(o, "left_leader") + 0.5, LANE_LEFT))  # the faster lanes are left
        if lane < self.lanes - 1 and self._gap_ok(o, "right_leader", "right_follower"):
            options.append((self._lane_speed(o, "right_leader"), LANE_RIGHT))
        best = max(options, default=(here, LANE_KEEP))
        if best[0] > here + 2.0:
            return best[1]
        return self._speed(o)

    def _merge(self, o: np.ndarray) -> int:
        """On the ramp or acceleration lane: take the first safe gap, else line up with the nearer gap."""
        v = o[0, 3]
        if o[0, 1] > WIDTH * (self.lanes + 1) - 1.0:  # still on the ramp: get up to the main road's speed
            return self._track(v, self.v_top)
        # A merge takes a shorter time gap than a lane change: the acceleration lane runs out.
        if self._gap_ok(o, "left_leader", "left_follower", headway=0.25):
            return LANE_LEFT
        ahead = driving.front_gap(o[ROW["left_leader"], 1]) if self._present(o, "left_leader") else np.inf
        behind = driving.rear_gap(o[ROW["left_follower"], 1]) if self._present(o, "left_follower") else np.inf
        if ahead < behind or behind < 15.0:  # the gap behind the vehicle alongside is nearer, or easier: drop back
            return self._track(v, v + o[ROW["left_leader"], 3] - 6.0)
        return self._track(v, self.v_top)  # pull ahead of the follower

    def _track(self, v: float, desired: float) -> int:
        """Move the target speed toward ``desired`` (the ego's IDM gets there within a few seconds)."""
        if v < min(desired, self.v_top) - 1.0:
            return ACCELERATE
        return DECELERATE if v > desired + 1.0 else LANE_KEEP

    def _ramp_conflict(self, o: np.ndarray) -> bool:
        """The ramp vehicle will reach the ego's lane near the ego: it is beside or ahead, within ~60 m."""
        if not self._present(o, "ramp") or self._lane(o) != self.lanes - 1:
            return False
        return bool(-15.0 < o[ROW["ramp"], 1] < 60.0)

    def _yield(self, o: np.ndarray) -> int:
        """Make room for the ramp vehicle: move left if safe, else let it in ahead (close) or pass it (behind)."""
        if self._gap_ok(o, "left_leader", "left_follower"):
            return LANE_LEFT
        dx = o[ROW["ramp"], 1]
        if 0.0 < dx < 30.0:
            return DECELERATE if o[0, 3] > 18.0 else LANE_KEEP
        return ACCELERATE if dx <= 0.0 else self._speed(o)
