"""What the viewer topics show, as plain data: the relevance matrix as an RGB image, the scene as boxes and text.

NumPy only (no rclpy): ``agrl_ros.nodes.viewer_msgs`` turns these into ``sensor_msgs/Image`` and
``visualization_msgs/MarkerArray``, and ``agrl render`` reads them back from a bag.

One fixed colour scale for every frame, so two frames can be compared by eye. LRP-KAN relevances are
conservation-normalised (each action's row sums to its Q-value, |Q| ≲ 2 for the shipped policy), but single
cells reach ±48 where large contributions cancel; on the shipped policy's lane-change states the median |r|
is 0.03, the 90th percentile 0.3 and the 99th 3. A linear scale bounded at 1 would leave the median cell at
3 % colour and clip the top 5 %, one bounded per frame would make frames incomparable; so the scale is a
signed log, fixed at both ends:

    v = sign(r) · log(1 + |r| / FLOOR) / log(1 + BOUND / FLOOR),  clipped to [-1, 1]

FLOOR = 0.01 (below it the scale is about linear and nearly white), BOUND = 10 (full colour at and beyond):
|r| 0.01 → 0.10, 0.1 → 0.35, 1 → 0.67, 10 → 1, so each decade above 0.1 is about a third of the range.
v maps linearly from white to ColorBrewer RdBu's ends: red for positive relevance (the feature raises Q_a),
blue for negative.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from msg_spec.observation import OBSERVATION, decode
from msg_spec.topics import FEATURES_PER_VEHICLE, RAMP_SLOT, VEHICLE_SLOTS

RELEVANCE_FLOOR = 0.01
RELEVANCE_BOUND = 10.0
POSITIVE_RGB = (178, 24, 43)  # RdBu's red end
NEGATIVE_RGB = (33, 102, 172)  # RdBu's blue end
CELL_PX = 12  # one relevance cell is CELL_PX × CELL_PX pixels
GAP_PX = 2  # a grey column between two vehicle slots' features
MARK_PX = 4  # a strip left of the rows: black on the chosen action's row
GAP_RGB = (128, 128, 128)

VEHICLE_SIZE = (5.0, 2.0, 1.5)  # [m] length, width, height: highway-env's Vehicle.LENGTH, WIDTH
EDGE_SIZE = (200.0, 0.3, 0.05)  # [m] a road boundary drawn as a flat box, ± x_range around the ego
EDGE_RGBA = (0.6, 0.6, 0.6, 1.0)
TEXT_RGBA, CHOSEN_RGBA = (1.0, 1.0, 1.0, 1.0), (1.0, 0.85, 0.1, 1.0)
TEXT_HEIGHT = 2.0  # [m]
N_FEATURES = len(FEATURES_PER_VEHICLE)
SLOTS = (*VEHICLE_SLOTS, RAMP_SLOT)


def scale(relevance: np.ndarray | float) -> np.ndarray:
    """The fixed signed-log scale: relevance → [-1, 1] (module docstring)."""
    r = np.asarray(relevance, dtype=np.float64)
    return np.clip(
        np.sign(r) * np.log1p(np.abs(r) / RELEVANCE_FLOOR) / np.log1p(RELEVANCE_BOUND / RELEVANCE_FLOOR), -1.0, 1.0
    )


def colours(values: np.ndarray) -> np.ndarray:
    """Scaled values in [-1, 1] → uint8 RGB ``[..., 3]``: white at 0, RdBu's red at +1, its blue at -1."""
    v = np.clip(np.asarray(values, dtype=np.float64), -1.0, 1.0)[..., None]
    end = np.where(v >= 0, np.array(POSITIVE_RGB, dtype=np.float64), np.array(NEGATIVE_RGB, dtype=np.float64))
    return np.rint(255.0 + np.abs(v) * (end - 255.0)).astype(np.uint8)


def relevance_colour(relevance: np.ndarray | float) -> np.ndarray:
    """Relevance → uint8 RGB on the fixed scale."""
    return colours(scale(relevance))


def column_starts(n_features: int, cell: int = CELL_PX) -> np.ndarray:
    """Left pixel of each feature's cell: after the mark strip, with a gap after every vehicle slot."""
    f = np.arange(n_features)
    return MARK_PX + f * cell + (f // N_FEATURES) * GAP_PX


@functools.lru_cache(maxsize=8)
def _pixel_columns(n_features: int, cell: int) -> np.ndarray:
    """Pixel column → entry of a row's palette: feature f, ``F`` = the mark strip, ``F + 1`` = a gap."""
    starts = column_starts(n_features, cell)
    columns = np.full(int(starts[-1]) + cell, n_features + 1)
    columns[:MARK_PX] = n_features
    for f, start in enumerate(starts):
        columns[start : start + cell] = f
    columns.setflags(write=False)
    return columns


def relevance_image(relevance: np.ndarray, chosen: int | None = None, cell: int = CELL_PX) -> np.ndarray:
    """``[A, F]`` relevance → ``[A·cell, MARK + F·cell + gaps, 3]`` uint8 RGB: row a, column f is r_a(f).

    Grey gaps separate the vehicle slots (6 features each); the strip on the left is black on ``chosen``'s row.
    Built as one gather of a per-row palette and one row repeat (per decision, so no per-cell loop).
    """
    r = np.asarray(relevance, dtype=np.float64)
    n_actions, n_features = r.shape
    palette = np.empty((n_actions, n_features + 2, 3), dtype=np.uint8)
    palette[:, :n_features] = relevance_colour(r)
    palette[:, n_features] = 255
    if chosen is not None:
        palette[chosen, n_features] = 0
    palette[:, n_features + 1] = GAP_RGB
    return np.repeat(palette[:, _pixel_columns(n_features, cell)], cell, axis=0)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the ego frame (REP 103: x forward, y left, z up), centre and size in metres."""

    name: str  # vehicle slot ("ego", "leader", ...) or "left_edge" / "right_edge"
    x: float
    y: float
    z: float
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    relevance: float  # summed relevance of the slot's features for the chosen action (0 for the edges)


@dataclass(frozen=True)
class Label:
    """A text facing the viewer, anchored at (x, y, z) in the ego frame."""

    name: str  # "q/<action>" or "maneuver"
    x: float
    y: float
    z: float
    text: str
    rgba: tuple[float, float, float, float]


def scene(
    obs: np.ndarray,
    relevance: np.ndarray,
    q: np.ndarray,
    action: int,
    action_names: Sequence[str],
    explored: bool = False,
    ranges: Mapping[str, float] = OBSERVATION,
    rule: str = "lrp",
    veto: tuple[str, int] | None = None,
) -> tuple[list[Box], list[Label]]:
    """The ego and every present vehicle as boxes coloured by their summed relevance for ``action``, the two
    road boundaries, and one label per action's Q-value (the chosen one highlighted) plus the maneuver's name
    and the relevance rule (``lrp`` or ``lrp-ref``: what the colours mean differs).

    ``action`` is the policy's choice, which the relevance describes. ``veto`` is (the rule it failed, the maneuver
    sent) when the supervisor vetoed it: the maneuver label then says so and names what was sent, which under
    enforce is another maneuver.

    The observation's lateral offsets are highway-env's (y grows to the right); the ego frame's y grows to
    the left, so a left-lane vehicle has y > 0. The ego's own x, y features are its distances to the left
    and right road boundaries.
    """
    rows = decode(obs, ranges)
    per_slot = np.asarray(relevance, dtype=np.float64)[action].reshape(-1, N_FEATURES).sum(axis=1)
    rgb = relevance_colour(per_slot).tolist()  # all slots at once: NumPy calls per box would cost ~10 µs each
    height = VEHICLE_SIZE[2]
    boxes = []
    for i, row in enumerate(rows.tolist()):
        if row[0] < 0.5:  # presence 0: the slot is empty
            continue
        x, y = (0.0, 0.0) if i == 0 else (row[1], -row[2])
        rgba = (rgb[i][0] / 255.0, rgb[i][1] / 255.0, rgb[i][2] / 255.0, 1.0)
        boxes.append(Box(SLOTS[i], x, y, height / 2, VEHICLE_SIZE, rgba, float(per_slot[i])))
    left, right = float(rows[0, 1]), float(rows[0, 2])
    boxes.append(Box("left_edge", 0.0, left, 0.0, EDGE_SIZE, EDGE_RGBA, 0.0))
    boxes.append(Box("right_edge", 0.0, -right, 0.0, EDGE_SIZE, EDGE_RGBA, 0.0))
    # The Q-values in a column beside the left boundary, top to bottom in action order: in a top-down view
    # labels stacked in z would overlap.
    labels = [
        Label(
            f"q/{name}",
            5.0 * (len(q) // 2 - a),
            left + 6.0,
            0.0,
            f"{'> ' if a == action else ''}{name}  Q {float(q[a]):+.3f}",
            CHOSEN_RGBA if a == action else TEXT_RGBA,
        )
        for a, name in enumerate(action_names[: len(q)])
    ]
    maneuver = action_names[action] + (" (explored)" if explored else "")
    if veto is not None:
        maneuver += f"  vetoed: {veto[0]}, sent {action_names[veto[1]]}"
    labels.append(Label("maneuver", 0.0, 0.0, height + 1.5, maneuver, CHOSEN_RGBA))
    labels.append(Label("rule", 0.0, 0.0, height + 1.5 + 1.5 * TEXT_HEIGHT, f"relevance: {rule}", TEXT_RGBA))
    return boxes, labels
