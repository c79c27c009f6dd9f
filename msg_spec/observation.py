"""What the observation's numbers mean: the default ranges it is scaled by, the lane width, and ``decode``.

Plain data and NumPy (no highway-env import), so a decision node, a viewer or the safety supervisor can read
an observation without the simulator; ``sim_bridge`` builds observations with these same ranges. The slot and
feature names and their order are in ``msg_spec.topics`` (docs/CONVENTIONS.md).

Per slot: presence, x, y, vx, vy, ax. The ego's x and y are its distances to the left and right road
boundaries and vx, vy its own velocity; the other slots' x, y, vx, vy are relative to the ego and ax is that
vehicle's own longitudinal acceleration. Each value is divided by its range and clipped to [-1, 1].
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from msg_spec.topics import FEATURES_PER_VEHICLE

LANE_WIDTH = 4.0  # [m] highway-env's StraightLane.DEFAULT_WIDTH, every lane of every scenario

# The ranges each feature is divided by (every scenario's default; an env config may override them).
OBSERVATION: dict[str, float] = {
    "perception_range": 100.0,  # [m] longitudinal reach of the sensors; beyond it a vehicle is absent
    "x_range": 100.0,  # [m] relative longitudinal position of others
    "y_range": 20.0,  # [m] relative lateral position of others (ramp vehicle can be ~15 m to the side)
    "boundary_range": 24.0,  # [m] ego's distances to the left/right road boundaries
    "ego_speed_range": 40.0,  # [m/s] ego's own vx (highway-env MAX_SPEED)
    "speed_range": 20.0,  # [m/s] relative vx of others
    "vy_range": 5.0,  # [m/s] vy (ego's own, others' relative)
    "acc_range": 6.0,  # [m/s2] longitudinal acceleration (IDM ACC_MAX)
}


def ranges_of(config: Mapping[str, Any]) -> dict[str, float]:
    """The ranges an env config or a bridge's spec scales by: its ``observation`` entries over the defaults."""
    return {**OBSERVATION, **config.get("observation", {})}


def scales(ranges: Mapping[str, float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """What each feature was divided by: ``(ego row, other rows)``, six factors each (presence: 1)."""
    ego = (
        1.0,
        ranges["boundary_range"],
        ranges["boundary_range"],
        ranges["ego_speed_range"],
        ranges["vy_range"],
        ranges["acc_range"],
    )
    other = (1.0, ranges["x_range"], ranges["y_range"], ranges["speed_range"], ranges["vy_range"], ranges["acc_range"])
    return ego, other


def decode(obs: np.ndarray, ranges: Mapping[str, float] = OBSERVATION) -> np.ndarray:
    """The scaled observation back in metres, m/s and m/s²: ``[slot, feature]`` (clipped values stay clipped).

    Row 0 is the ego (x, y = distances to the left and right boundary, vx, vy its own velocity), the other rows
    are relative to the ego, with presence 0 rows all zero. Accepts the flat 36/42 values or ``[slots, 6]``.
    """
    ego, other = scales(ranges)
    rows = np.asarray(obs, dtype=np.float64).reshape(-1, len(FEATURES_PER_VEHICLE))
    out = rows * np.array(other)
    out[0] = rows[0] * np.array(ego)
    return out
