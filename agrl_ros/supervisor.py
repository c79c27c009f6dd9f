"""A safety supervisor: checks a maneuver against explicit driving rules before it is sent (issue 24).

It reads only the observation, as the reference policies do (``msg_spec.driving`` holds the rules both use),
so it runs in the decision node without highway-env. In ``enforce`` mode a maneuver that fails a rule is
replaced by the policy's best-ranked maneuver (by its Q-values) that passes every rule, or, when none passes,
by the safest one; ``monitor`` only reports; ``off`` evaluates nothing. docs/safety.md lists the rules, their
margins' units, how the thresholds were tuned, and what the supervisor cannot see.

Each rule's margin is > 0 when it is satisfied and <= 0 when violated. A maneuver is checked only against the
rules that apply to it (``Verdict.margins`` holds those), and an empty slot or a gap that is not closing
gives a capped margin, so every margin is finite.

A lane change into no lane is ignored by the ego (``sim_bridge.vehicles.EgoVehicle.command``): it is judged as
what the ego does with it, lane keep, and is no veto when lane keep passes (``Verdict.no_lane``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_spec import driving
from msg_spec.observation import LANE_WIDTH, OBSERVATION, ranges_of
from msg_spec.topics import ACTION_NAMES, SAFE_ACTION, SCENARIOS, action_names

MODES = ("off", "monitor", "enforce")
# Each rule with its margin's unit, in the order they are checked: Verdict.rule names the first one failed.
UNITS: dict[str, str] = {
    "change_under_way": "m",  # how far a lane change under way is past the halfway line (before it: unobserved)
    "target_front_gap": "m",  # bumper gap to the target lane's leader minus the safe gap behind it
    "target_front_ttc": "s",  # time-to-collision with the target lane's leader minus the minimum
    "target_rear_gap": "m",  # bumper gap to the target lane's follower minus the safe gap it needs
    "target_rear_ttc": "s",  # time-to-collision of the target lane's follower minus the minimum
    "lane_end": "m",  # distance to the acceleration lane's end minus the room a merge needs (merging)
    "front_ttc": "s",  # time-to-collision with the leader minus the minimum (raising the target speed)
    "front_headway": "s",  # time headway to the leader minus the minimum (raising the target speed)
}
RULES: tuple[str, ...] = tuple(UNITS)
LANE_LEFT, LANE_KEEP, LANE_RIGHT, ACCELERATE, DECELERATE = range(len(ACTION_NAMES))
# The fixed ranking when no Q-values are given: keep, slow down, speed up, then lane changes.
SAFE_ORDER = (SAFE_ACTION, DECELERATE, ACCELERATE, LANE_LEFT, LANE_RIGHT)
TTC_CAP = 100.0  # [s] the time-to-collision of a gap that is not closing, or of an empty slot
GAP_CAP = 100.0  # [m] the gap margin of an empty slot (the sensors' reach)
# Rules whose failure ends the task rather than risks a collision: a safest maneuver is chosen by the other
# rules' margins first (a missed merge costs less than a crash).
TASK_RULES = frozenset({"lane_end"})


@dataclass(frozen=True)
class Thresholds:
    """The rules' parameters (tuned on validation episodes, docs/safety.md)."""

    ttc: float = 1.25  # [s] least time-to-collision with a target lane's leader or follower, or the leader
    headway: float = 0.0  # [s] time gap in a target lane's safe gap, on top of the margin
    margin: float = 1.0  # [m] standstill bumper gap in the safe gap
    braking: float = 6.0  # [m/s2] deceleration the rear car may need to shed the closing speed (IDM's ACC_MAX)
    front_headway: float = 0.5  # [s] least time headway to the leader before raising the target speed
    change_time: float = 2.0  # [s] a merge's lane change: the acceleration lane must last this long at speed
    moving: float = 0.5  # [m/s] lateral speed above which a lane change is under way (the expert's)


@dataclass(frozen=True)
class Verdict:
    proposed: int  # the policy's maneuver
    action: int  # the maneuver to send: == proposed unless mode == "enforce" and proposed failed
    rule: str  # "" if proposed passed, else the first rule it failed
    margins: dict[str, float]  # per rule that applies to `proposed` (lane keep's if no_lane): > 0 satisfied
    no_lane: bool = False  # proposed is a lane change into no lane, which the ego ignores: judged as lane keep

    @property
    def vetoed(self) -> bool:
        """The proposed maneuver failed a rule (in monitor mode as well, where it is still sent)."""
        return bool(self.rule)


class Scene:
    """The scalars of one observation the rules read, decoded (m, m/s). A plain class: it is built per check."""

    __slots__ = ("v", "vy", "left", "lane", "slots", "ramp")

    def __init__(
        self,
        v: float,
        vy: float,
        left: float,
        slots: tuple[tuple[float, float, float], ...],
        ramp: tuple[float, float, float] | None,
    ) -> None:
        self.v = v  # ego speed
        self.vy = vy  # ego lateral speed (> 0: to the right)
        self.left = left  # distance to the left road boundary
        self.lane = driving.lane(left)  # nearest lane, 0 = leftmost
        self.slots = slots  # rows 1..5 (leader, left leader, left follower, right leader, right follower): p, dx, vx
        self.ramp = ramp  # row 6 (yielding): the ramp vehicle, which merges into the rightmost lane


class Supervisor:
    def __init__(
        self,
        scenario: str,
        mode: str = "enforce",
        *,
        ranges: Mapping[str, float] | None = None,
        lanes: int | None = None,
        thresholds: Thresholds | None = None,
    ) -> None:
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIOS)}")
        if mode not in MODES:
            raise ValueError(f"unknown supervisor mode {mode!r}; choose from {', '.join(MODES)}")
        self.scenario, self.mode = scenario, mode
        self.ranges = dict(OBSERVATION if ranges is None else ranges)
        self.lanes = int(driving.LANES[scenario] if lanes is None else lanes)
        self.t = thresholds or Thresholds()
        self.n_actions = len(action_names(scenario))
        self.safe_order = tuple(a for a in SAFE_ORDER if a < self.n_actions)
        r = self.ranges
        self._scale = (r["boundary_range"], r["ego_speed_range"], r["vy_range"], r["x_range"], r["speed_range"])
        self._merging = scenario == "merging"

    @classmethod
    def from_config(cls, scenario: str, config: Mapping[str, Any], mode: str = "enforce") -> Supervisor:
        """The supervisor for an env with this config (its observation ranges and number of lanes)."""
        return cls(scenario, mode, ranges=ranges_of(config), lanes=config.get("lanes_count"))

    # ---- the observation
    def scene(self, obs: np.ndarray) -> Scene:
        """The decoded scalars of ``obs`` (``msg_spec.observation.decode``'s values, without the array)."""
        o = np.asarray(obs).reshape(-1).tolist()
        boundary, ego_speed, vy_range, x, vx = self._scale
        slots = (  # unrolled: this runs at every decision
            (o[6], o[7] * x, o[9] * vx),
            (o[12], o[13] * x, o[15] * vx),
            (o[18], o[19] * x, o[21] * vx),
            (o[24], o[25] * x, o[27] * vx),
            (o[30], o[31] * x, o[33] * vx),
        )
        ramp = (o[36], o[37] * x, o[39] * vx) if len(o) > 36 else None
        return Scene(o[3] * ego_speed, o[4] * vy_range, o[1] * boundary, slots, ramp)

    # ---- the rules
    def margins(self, s: Scene, action: int) -> dict[str, float]:
        """Every rule that applies to ``action`` in scene ``s``, with its margin (> 0 satisfied)."""
        t = self.t
        if action in (LANE_LEFT, LANE_RIGHT):
            left = action == LANE_LEFT
            out = {"change_under_way": self._past_halfway(s)}
            leaders, followers = [s.slots[1 if left else 3]], [s.slots[2 if left else 4]]
            if s.ramp is not None and s.lane + (-1 if left else 1) == self.lanes - 1 and driving.present(s.ramp[0]):
                (leaders if s.ramp[1] > 0 else followers).append(s.ramp)  # it merges into that lane
            gap, ttc = GAP_CAP, TTC_CAP
            for p, dx, rel in leaders:
                if driving.present(p):
                    gap = min(gap, driving.leader_gap_margin(dx, rel, s.v, t.headway, t.margin, t.braking))
                    ttc = min(ttc, min(driving.time_to_collision(driving.front_gap(dx), -rel), TTC_CAP) - t.ttc)
            out["target_front_gap"], out["target_front_ttc"] = gap, ttc
            gap, ttc = GAP_CAP, TTC_CAP
            for p, dx, rel in followers:
                if driving.present(p):
                    gap = min(gap, driving.follower_gap_margin(dx, rel, s.v, t.headway, t.margin, t.braking))
                    ttc = min(ttc, min(driving.time_to_collision(driving.rear_gap(dx), rel), TTC_CAP) - t.ttc)
            out["target_rear_gap"], out["target_rear_ttc"] = gap, ttc
            if not left and self._merging:
                out.update(self._lane_end(s))
            return out
        out = self._lane_end(s) if self._merging else {}
        if action == ACCELERATE:
            p, dx, rel = s.slots[0]
            # Only merging has a lane end; elsewhere a standing leader is a vehicle (a wreck, a jam) to keep off.
            lane_end = self._merging and driving.is_lane_end(p, s.v, rel, self.ranges["speed_range"])
            if driving.present(p) and not lane_end:
                gap = driving.front_gap(dx)
                out["front_ttc"] = min(driving.time_to_collision(gap, -rel), TTC_CAP) - t.ttc
                out["front_headway"] = min(driving.time_headway(gap, s.v), TTC_CAP) - t.front_headway
            else:
                out["front_ttc"], out["front_headway"] = TTC_CAP, TTC_CAP
        return out

    def into_no_lane(self, s: Scene, action: int) -> bool:
        """``action`` is a lane change the ego ignores: no lane lies beyond the one it is in or heading for in
        that direction (from the merging ramp: none either way; the ego cannot change right onto the
        acceleration lane). A lane change under way that has not passed the halfway line heads for the next
        lane, so from there the way back is a lane change."""
        if action not in (LANE_LEFT, LANE_RIGHT):
            return False
        if self._merging and driving.on_ramp(s.left, self.lanes):
            return True
        heading = s.lane
        if abs(s.vy) > self.t.moving:
            offset = driving.lane_offset(s.left)
            heading += 1 if s.vy > 0 and offset > 0 else -1 if s.vy < 0 and offset < 0 else 0
        return heading <= 0 if action == LANE_LEFT else heading >= self.lanes - 1

    def judged(self, s: Scene, action: int) -> dict[str, float]:
        """The margins ``action`` is judged by: its own, or lane keep's for a lane change into no lane."""
        return self.margins(s, LANE_KEEP if self.into_no_lane(s, action) else action)

    def _past_halfway(self, s: Scene) -> float:
        """A lane change under way that has not passed the halfway line still has the old lane's neighbours in
        the slots, not those of the lane a further change would enter: negative until it passes."""
        if abs(s.vy) <= self.t.moving:
            return LANE_WIDTH / 2
        offset = driving.lane_offset(s.left)
        return -offset if s.vy > 0 else offset

    def _lane_end(self, s: Scene) -> dict[str, float]:
        """On the acceleration lane with its end ahead: the end must be further than a merge takes at speed."""
        p, dx, rel = s.slots[0]
        if s.lane < self.lanes or not driving.is_lane_end(p, s.v, rel, self.ranges["speed_range"]):
            return {}
        return {"lane_end": driving.front_gap(dx) - (driving.MARGIN + s.v * self.t.change_time)}

    # ---- the verdict
    def check(self, obs: np.ndarray, q: np.ndarray | None = None, proposed: int | None = None) -> Verdict:
        """Check ``proposed`` (default: argmax ``q``) in ``obs``; in enforce mode replace it if it fails."""
        ranked = None if q is None else np.asarray(q).tolist()
        if proposed is None:
            if ranked is None:
                raise ValueError("Supervisor.check needs the policy's Q-values or its proposed maneuver")
            proposed = max(range(len(ranked)), key=ranked.__getitem__)  # argmax: the first of equal maxima
        proposed = int(proposed)
        if self.mode == "off":
            return Verdict(proposed, proposed, "", {})
        s = self.scene(obs)
        no_lane = self.into_no_lane(s, proposed)
        margins = self.margins(s, LANE_KEEP if no_lane else proposed)
        rule = _first_failed(margins)
        if not rule or self.mode == "monitor":
            return Verdict(proposed, proposed, rule, margins, no_lane)
        return Verdict(proposed, self._replacement(s, ranked), rule, margins, no_lane)

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """bool[n_actions]: which maneuvers pass every rule in ``obs`` (whatever the mode)."""
        s = self.scene(obs)
        return np.array([not _first_failed(self.judged(s, a)) for a in range(self.n_actions)])

    def _replacement(self, s: Scene, q: list[float] | None) -> int:
        """The best-ranked maneuver that passes every rule, else the safest one. A lane change into no lane is
        never chosen: lane keep, always a candidate, is what the ego would make of it."""
        order = self.safe_order if q is None else sorted(range(len(q)), key=lambda a: -q[a])  # stable: ties by index
        every = [(a, self.margins(s, a)) for a in order if not self.into_no_lane(s, a)]
        for a, m in every:
            if not _first_failed(m):
                return a
        return max(every, key=lambda am: self._safety(s, am[1]))[0]

    def _safety(self, s: Scene, margins: dict[str, float]) -> tuple[float, float]:
        """(worst collision margin, worst task margin), metres turned into seconds at the ego's speed: larger is
        safer, a collision rule first."""
        per_metre = 1.0 / max(s.v, 1.0)
        worst = [math.inf, math.inf]
        for rule, m in margins.items():
            value = m * per_metre if UNITS[rule] == "m" else m
            k = int(rule in TASK_RULES)
            worst[k] = min(worst[k], value)
        return worst[0], worst[1]


def _first_failed(margins: dict[str, float]) -> str:
    """The first rule (in RULES order: ``margins`` are built in it) whose margin is <= 0 (or NaN), or ""."""
    for rule, m in margins.items():
        if not m > 0.0:
            return rule
    return ""
