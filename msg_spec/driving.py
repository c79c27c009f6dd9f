"""Driving rules read from the observation alone: lanes, gaps, time-to-collision, headway, the lane end.

The one home of the rules that ``sim_bridge.reference``'s expert drives by and ``agrl_ros.supervisor`` checks
maneuvers with (plain Python floats, no highway-env import). Every function takes decoded values
(``msg_spec.observation.decode``): metres, m/s; the ego's lateral position is its distance to the left road
boundary; an other vehicle's ``dx``/``rel_vx`` are relative to the ego. highway-env's y grows to the right, so
lane 0 is the leftmost lane and a left lane change lowers the lane index.
"""

from __future__ import annotations

import math

from msg_spec.observation import LANE_WIDTH

# Main-road lanes of each scenario by default (an env's ``lanes_count`` may differ; merging adds an
# acceleration lane, index LANES, to the right of the main road).
LANES = {"lane-change": 4, "yielding": 2, "merging": 2}
LENGTH = 5.0  # [m] highway-env's vehicle length: centre distances minus this are bumper gaps
# The expert's gap acceptance (``safe_gap``'s defaults): a standstill margin, a time gap on top of it, and the
# deceleration the rear car may need to shed the closing speed (IDM's comfortable braking is 5 m/s²).
MARGIN = 5.0  # [m]
HEADWAY = 0.5  # [s]
BRAKING = 3.0  # [m/s²]


def lane(left: float) -> int:
    """Index of the lane the ego is nearest to (0 = leftmost), from its distance to the left boundary."""
    return int(round((left - LANE_WIDTH / 2) / LANE_WIDTH))


def lane_offset(left: float) -> float:
    """Lateral offset [m] of the ego from its nearest lane's centre (> 0: to the right of it)."""
    return (left - LANE_WIDTH / 2) - LANE_WIDTH * lane(left)


def present(presence: float) -> bool:
    """A slot holds a vehicle (presence is 0 or 1 in the observation)."""
    return presence > 0.5


def changing_lane(vy: float, offset: float) -> bool:
    """A lane change is under way: the ego moves sideways, or is still far from a lane centre."""
    return abs(vy) > 0.5 or abs(offset) > 0.6


def on_ramp(left: float, lanes: int) -> bool:
    """The ego is on the merging ramp, right of the acceleration lane (the ramp bends: lateral speed there is
    no lane change)."""
    return left > LANE_WIDTH * (lanes + 0.5) + 0.5


def front_gap(dx: float) -> float:
    """Bumper gap [m] to a vehicle ahead whose centre is ``dx`` > 0 ahead of the ego's."""
    return dx - LENGTH


def rear_gap(dx: float) -> float:
    """Bumper gap [m] to a vehicle behind whose centre is ``-dx`` >= 0 behind the ego's."""
    return -dx - LENGTH


def safe_gap(
    v_behind: float, closing: float, headway: float = HEADWAY, margin: float = MARGIN, braking: float = BRAKING
) -> float:
    """Bumper gap [m] the rear car of a pair needs: a standstill margin, a time gap at its speed ``v_behind``,
    and room to shed the ``closing`` speed (rear minus front, m/s) at ``braking``."""
    return margin + headway * v_behind + max(closing, 0.0) ** 2 / (2 * braking)


def leader_gap_margin(
    dx: float,
    rel_vx: float,
    v: float,
    headway: float = HEADWAY,
    margin: float = MARGIN,
    braking: float = BRAKING,
) -> float:
    """Bumper gap minus ``safe_gap`` [m] behind a leader ``dx`` ahead moving ``rel_vx`` relative to the ego
    (at speed ``v``): < 0 when the ego, the rear car, would be too close."""
    return front_gap(dx) - safe_gap(v, -rel_vx, headway, margin, braking)


def follower_gap_margin(
    dx: float,
    rel_vx: float,
    v: float,
    headway: float = HEADWAY,
    margin: float = MARGIN,
    braking: float = BRAKING,
) -> float:
    """Bumper gap minus ``safe_gap`` [m] ahead of a follower ``-dx`` behind moving ``rel_vx`` relative to the
    ego (at speed ``v``): < 0 when that follower, the rear car, would be too close."""
    return rear_gap(dx) - safe_gap(v + rel_vx, rel_vx, headway, margin, braking)


def time_to_collision(gap: float, closing: float) -> float:
    """Seconds until a ``gap`` [m] closing at ``closing`` [m/s] is gone; infinite when it is not closing."""
    return gap / closing if closing > 0.0 else math.inf


def time_headway(gap: float, v: float) -> float:
    """Seconds the rear car at speed ``v`` takes to cover the ``gap``; infinite at standstill."""
    return gap / v if v > 0.0 else math.inf


def is_lane_end(presence: float, v: float, rel_vx: float, speed_range: float) -> bool:
    """The merging lane's end marker, seen as a standing object: absolute speed ~0, or relative speed clipped
    at ``-speed_range`` (the observation's range)."""
    return present(presence) and (v + rel_vx < 0.5 or rel_vx <= 0.99 * -speed_range)
