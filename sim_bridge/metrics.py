"""Per-episode metrics from the step (reward, info) stream: for the training CSV, the CLI and the ROS bridge."""

from __future__ import annotations

from typing import Any


class EpisodeMetrics:
    """Accumulate ``add(reward, info)`` per step; ``summary()`` gives one row of episode metrics.

    Costs are summed over the episode (like the return); ``avg_speed`` is the mean over steps.
    """

    KEYS = (
        "return",
        "success",
        "collision",
        "avg_speed",
        "safety_cost",
        "comfort_cost",
        "merge_cost",
        "steps",
        "lane_changes",
        "sim_time",
    )

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.ret = 0.0
        self.steps = 0
        self.speed_sum = 0.0
        self.safety = self.comfort = self.merge = 0.0
        self.collision = False
        self.success = False
        self.lane_changes = 0
        self.sim_time = 0.0

    def add(self, reward: float, info: dict[str, Any]) -> None:
        self.ret += float(reward)
        self.steps += 1
        self.speed_sum += float(info.get("speed", 0.0))
        self.safety += float(info.get("safety_cost", 0.0))
        self.comfort += float(info.get("comfort_cost", 0.0))
        self.merge += float(info.get("merge_cost", 0.0))
        self.collision = self.collision or bool(info.get("collision", False))
        self.lane_changes += int(bool(info.get("lane_change", False)))
        self.sim_time = float(info.get("time", self.sim_time))
        if "success" in info:  # present on the last step only
            self.success = bool(info["success"])

    def summary(self) -> dict[str, float | int | bool]:
        return {
            "return": self.ret,
            "success": self.success,
            "collision": self.collision,
            "avg_speed": self.speed_sum / self.steps if self.steps else 0.0,
            "safety_cost": self.safety,
            "comfort_cost": self.comfort,
            "merge_cost": self.merge,
            "steps": self.steps,
            "lane_changes": self.lane_changes,
            "sim_time": self.sim_time,
        }
