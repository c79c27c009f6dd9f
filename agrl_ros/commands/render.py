"""Render recorded attribution viewers (attribution/image, scene/markers) from a bag into one PNG.

``agrl render runs/bag1 --out docs/figures/lane_change_attribution.png`` reads the decision node's
``attribution/image`` and ``scene/markers`` from a bag (``agrl record ... --topics image markers ...``),
decodes the images back to pixels and draws the markers top-down in the ego frame, coloured as published,
with the Q-values and the chosen maneuver, for ``--frames`` decisions around the first lane change
(``--around INDEX`` picks another decision, counted in recorded order from 0).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agrl_ros.commands._args import UsageError, at_least

CUBE, TEXT_VIEW_FACING = 1, 9  # visualization_msgs/Marker types
SHORT = {"presence": "p"}  # a feature label that must fit one relevance cell


@dataclass
class Frame:
    """One decision as recorded: its stamp, the relevance image's pixels and the markers (rosbags objects)."""

    stamp: tuple[int, int]
    pixels: np.ndarray  # [H, W, 3] uint8
    markers: list[Any]

    def text(self, ns: str) -> str:
        return next((m.text for m in self.markers if m.ns == ns and m.type == TEXT_VIEW_FACING), "")

    @property
    def maneuver(self) -> str:
        return self.text("maneuver")

    @property
    def left_edge(self) -> float:
        """Distance to the left road boundary [m] (NaN if not drawn): it jumps by a lane when the ego changes lane."""
        return next((m.pose.position.y for m in self.markers if m.ns == "left_edge" and m.type == CUBE), float("nan"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agrl_ros.commands._args import ros_namespace

    parser.add_argument("bag", help="rosbag2 directory recorded with the image and markers topics")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--namespace", type=ros_namespace, default="/agrl", help="namespace of the recorded loop")
    parser.add_argument("--frames", type=at_least(1), default=4, help="decisions to draw")
    parser.add_argument(
        "--around",
        default="lane-change",
        help="'lane-change' (from one decision before the first lane change that happened) or the "
        "index of the first decision to draw",
    )


def read_frames(bag: str | Path, namespace: str) -> list[Frame]:
    """Every decision whose image and markers were both recorded, paired by stamp, in recorded order."""
    from agrl_ros.recording import read_bag
    from msg_spec import TOPICS

    image_topic, markers_topic = TOPICS["image"].name(namespace), TOPICS["markers"].name(namespace)
    images: dict[tuple[int, int], np.ndarray] = {}
    marker_sets: list[tuple[tuple[int, int], list[Any]]] = []
    for message in read_bag(bag, [image_topic, markers_topic]):
        msg = message.decode()
        if message.topic == image_topic:
            if msg.encoding != "rgb8":
                raise UsageError(f"{bag}: an {msg.encoding} image on {image_topic}; rgb8 expected")
            rows = np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
            images[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = rows[:, : 3 * msg.width].reshape(
                msg.height, msg.width, 3
            )
        else:
            stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in msg.markers}
            marker_sets.append((stamps.pop() if len(stamps) == 1 else (-1, -1), list(msg.markers)))
    # best effort: a decision whose image or markers the recorder missed is left out
    frames = [Frame(stamp, images[stamp], markers) for stamp, markers in marker_sets if stamp in images]
    if not frames:
        raise UsageError(
            f"{bag}: no decision with both {image_topic} and {markers_topic} (recorded with "
            "`agrl record ... --topics image markers`, with the decision node's namespace?)"
        )
    return frames


def pick(frames: list[Frame], count: int, around: str) -> list[Frame]:
    if around == "lane-change":
        asked = [i for i, f in enumerate(frames) if f.maneuver.startswith(("lane_left", "lane_right"))]
        # asked for and done: the road edges move by more than half a lane (4 m) by the next decision; a
        # lane_right in the rightmost lane, say, changes nothing
        done = [i for i in asked if i + 1 < len(frames) and abs(frames[i + 1].left_edge - frames[i].left_edge) > 2.0]
        start = max(0, (done or asked or [0])[0] - 1)
    else:
        try:
            start = int(around)
        except ValueError:
            raise UsageError(f"--around {around!r}: 'lane-change' or a decision index") from None
        if not 0 <= start < len(frames):
            raise UsageError(f"--around {start}: the bag holds decisions 0 to {len(frames) - 1}")
    return frames[start : start + count]


def draw(frames: list[Frame], out: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from agrl_ros.report.plots import relevance_colour_bar
    from agrl_ros.viewers import GAP_PX, MARK_PX, N_FEATURES, SLOTS, column_starts
    from msg_spec.topics import FEATURES_PER_VEHICLE
    from sim_bridge.roads import WIDTH as LANE_WIDTH

    fig = plt.figure(figsize=(13, 2.3 * len(frames) + 0.9), layout="constrained")
    grid = fig.add_gridspec(len(frames) + 1, 2, width_ratios=(1.25, 1), height_ratios=[1] * len(frames) + [0.18])
    for row, frame in enumerate(frames):
        scene_ax, image_ax = fig.add_subplot(grid[row, 0]), fig.add_subplot(grid[row, 1])
        for m in frame.markers:
            if m.type != CUBE:
                continue
            x, y, length, width = m.pose.position.x, m.pose.position.y, m.scale.x, m.scale.y
            edge = m.ns.endswith("_edge")
            colour, outline = (m.color.r, m.color.g, m.color.b), "none" if edge else "black"
            box = Rectangle(
                (x - length / 2, y - width / 2),
                length,
                width,
                facecolor=colour,
                edgecolor=outline,
                lw=2.0 if m.ns == "ego" else 0.8,
            )
            scene_ax.add_patch(box)
            if not edge:
                scene_ax.text(x, y + width / 2 + 0.4, m.ns, ha="center", va="bottom", fontsize=7)
        edges = [m.pose.position.y for m in frame.markers if m.ns.endswith("_edge")]
        if len(edges) == 2:  # lane lines between the edges, for the eye (the markers carry only the edges)
            for y in np.arange(max(edges) - LANE_WIDTH, min(edges) + 0.5, -LANE_WIDTH):
                scene_ax.axhline(y, color="0.75", lw=0.8, ls="--", zorder=0)
        scene_ax.set_xlim(-100, 100)
        scene_ax.set_ylim(min(edges, default=-10) - 3, max(edges, default=10) + 5)
        scene_ax.set_ylabel("y [m] (left)")
        q_text = [m.text for m in frame.markers if m.ns.startswith("q/")]
        scene_ax.text(
            0.01,
            0.97,
            "\n".join(q_text),
            transform=scene_ax.transAxes,
            va="top",
            fontsize=8,
            family="monospace",
            bbox={"facecolor": "white", "alpha": 0.85, "lw": 0},
        )
        scene_ax.set_title(
            f"t = {frame.stamp[0] + frame.stamp[1] * 1e-9:.1f} s: {frame.maneuver}", fontsize=10, loc="left"
        )
        image_ax.imshow(frame.pixels, interpolation="nearest", aspect="auto")
        cell = frame.pixels.shape[0] // max(1, len(q_text))
        image_ax.set_yticks(
            [cell * (a + 0.5) for a in range(len(q_text))],
            [m.ns[2:] for m in frame.markers if m.ns.startswith("q/")],
            fontsize=8,
        )
        n_slots = max(1, round((frame.pixels.shape[1] - MARK_PX + GAP_PX) / (N_FEATURES * cell + GAP_PX)))
        starts = column_starts(N_FEATURES * n_slots, cell)
        # every cell's feature below, each vehicle slot's name above its six cells
        short = [SHORT.get(f, f) for f in FEATURES_PER_VEHICLE]
        image_ax.set_xticks(starts + cell / 2, short * n_slots, fontsize=6)
        slot_axis = image_ax.secondary_xaxis("top")
        slot_axis.set_xticks(starts[::N_FEATURES] + N_FEATURES * cell / 2, SLOTS[:n_slots], fontsize=7)
        slot_axis.tick_params(length=0)
        if row == len(frames) - 1:
            scene_ax.set_xlabel("x [m] (forward, ego frame)")
            image_ax.set_xlabel("each slot's features (p = presence; docs/CONVENTIONS.md)", fontsize=8)
    relevance_colour_bar(fig, fig.add_subplot(grid[len(frames), 1]), label="relevance")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    frames = pick(read_frames(args.bag, args.namespace), args.frames, args.around)
    draw(frames, args.out)
    print(f"{args.out}: {len(frames)} decisions ({', '.join(f.maneuver for f in frames)})")
    return 0
