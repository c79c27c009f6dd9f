"""The fixed-slot observation of paper §4.2 (docs/CONVENTIONS.md), built with NumPy.

Per slot: presence, x, y, vx, vy, ax. The ego's x and y are its distances to the left and right road
boundaries, its vx, vy its own velocity; for the other slots x, y, vx, vy are relative to the ego and ax is
that vehicle's own longitudinal acceleration. Each value is divided by its range in ``config["observation"]``
and clipped to [-1, 1]; ``msg_spec.observation`` holds the default ranges and ``decode``, the inverse. One pass
over the road's vehicles builds arrays; each slot is then one masked argmin, so a step costs O(vehicles), not
O(pairs).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from msg_spec.observation import decode  # noqa: F401  (its home is msg_spec; the name here stays public)
from msg_spec.topics import FEATURES_PER_VEHICLE as FEATURES  # msg_spec: the names' one home
from msg_spec.topics import RAMP_SLOT, VEHICLE_SLOTS
from sim_bridge.roads import WIDTH, Layout

SLOTS = (*VEHICLE_SLOTS, RAMP_SLOT)
MAIN_SLOTS = len(VEHICLE_SLOTS)


def feature_names(n_slots: int) -> tuple[str, ...]:
    """``("ego.presence", ..., "right_follower.ax"[, "ramp.ax"])`` for the first ``n_slots`` slots."""
    return tuple(f"{slot}.{feature}" for slot in SLOTS[:n_slots] for feature in FEATURES)


@dataclass
class Perceived:
    """What one observation saw: the observation, and which entity sits in each slot (None = absent)."""

    obs: np.ndarray
    slots: dict[str, RoadObject | None]

    def leader_gap(self, ego: Vehicle) -> float | None:
        """Bumper-to-bumper gap [m] to the leader in the ego's lane (eq. 30's d_safe)."""
        leader = self.slots["leader"]
        if leader is None:
            return None
        return float(leader.position[0] - ego.position[0] - (ego.LENGTH + leader.LENGTH) / 2)


def _kinematics(entities: list[RoadObject]) -> np.ndarray:
    """(n, 5) array: x, y, vx, vy, ax; a static object (the lane-end obstacle) has zero speed and acceleration."""
    rows = np.zeros((len(entities), 5))
    for i, e in enumerate(entities):
        vel = e.velocity
        action = getattr(e, "action", None)
        rows[i] = (e.position[0], e.position[1], vel[0], vel[1], action["acceleration"] if action else 0.0)
    return rows


def observe(
    ego: Vehicle,
    entities: list[RoadObject],
    layout: Layout,
    cfg: dict[str, Any],
    main_columns: int,
    with_ramp: bool,
) -> Perceived:
    """Observation of ``ego`` among ``entities`` (the road's vehicles and objects, ego included or not).

    ``main_columns``: the columns the six main-road slots may use (the ramp column counts for merging only).
    """
    others = [e for e in entities if e is not ego]
    kin = _kinematics(others)
    columns = np.array([layout.columns.get(e.lane_index, -1) for e in others], dtype=int)
    n_slots = MAIN_SLOTS + int(with_ramp)
    out = np.zeros((n_slots, 6))
    slots: dict[str, RoadObject | None] = {}

    # Ego: distances to the road boundaries, own velocity and acceleration.
    column = layout.columns.get(ego.lane_index, 0)
    y = ego.position[1]
    if column >= layout.lanes_count:  # on the ramp: its own lane's right edge is the boundary
        right = WIDTH / 2 - ego.lane.local_coordinates(ego.position)[1]
    else:
        right = layout.right_edge(ego.position[0], column) - y
    vel = ego.velocity
    out[0] = (
        1.0,
        (y + WIDTH / 2) / cfg["boundary_range"],
        right / cfg["boundary_range"],
        vel[0] / cfg["ego_speed_range"],
        vel[1] / cfg["vy_range"],
        ego.action["acceleration"] / cfg["acc_range"],
    )
    slots["ego"] = ego

    scale = np.array([cfg["x_range"], cfg["y_range"], cfg["speed_range"], cfg["vy_range"], cfg["acc_range"]])
    ego_kin = np.array([ego.position[0], y, vel[0], vel[1], 0.0])  # ax stays the vehicle's own
    rel = (kin - ego_kin) / scale if len(others) else kin
    dx = kin[:, 0] - ego.position[0] if len(others) else np.zeros(0)
    in_range = np.abs(dx) <= cfg["perception_range"]

    def put(row: int, name: str, mask: np.ndarray, key: np.ndarray) -> None:
        if mask.any():
            i = int(np.flatnonzero(mask)[np.argmin(key[mask])])
            out[row, 0] = 1.0
            out[row, 1:] = rel[i]
            slots[name] = others[i]
        else:
            slots[name] = None  # absent: presence 0 and zeros

    ahead, behind = dx > 0, dx <= 0
    for row, name, offset, front in (
        (1, "leader", 0, True),
        (2, "left_leader", -1, True),
        (3, "left_follower", -1, False),
        (4, "right_leader", 1, True),
        (5, "right_follower", 1, False),
    ):
        lane = column + offset
        valid = 0 <= lane < main_columns
        mask = in_range & (columns == lane) & (ahead if front else behind) & valid
        put(row, name, mask, np.abs(dx))

    if with_ramp:  # nearest vehicle on the ramp or the acceleration lane (vehicles only, not the lane end)
        on_ramp = np.array([e.lane_index in layout.ramp_lanes and isinstance(e, Vehicle) for e in others], dtype=bool)
        dist = np.hypot(dx, kin[:, 1] - y) if len(others) else np.zeros(0)
        put(6, "ramp", on_ramp & (dist <= cfg["perception_range"]), dist)

    obs = np.clip(out.reshape(-1), -1.0, 1.0).astype(np.float32)
    return Perceived(obs=obs, slots=slots)
