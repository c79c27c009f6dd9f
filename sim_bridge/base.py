"""What the three scenarios share: spaces, the decision step, reward, info, termination vs truncation.

Built on highway-env's ``AbstractEnv`` (config, viewer, ``time``), but with its own observation, action and
step: highway-env's Kinematics observation has no acceleration and builds a pandas frame per step, and its
meta-actions give a lateral-only ego no car-following.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.graphics import EnvViewer
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.objects import Obstacle

from msg_spec.topics import ACTION_NAMES
from sim_bridge.config import default_config, make_road, merge_config
from sim_bridge.observation import MAIN_SLOTS, Perceived, feature_names, observe
from sim_bridge.reward import step_reward
from sim_bridge.roads import Layout
from sim_bridge.traffic import Traffic
from sim_bridge.vehicles import EgoVehicle


class AgrlEnv(AbstractEnv):
    """Base of the scenarios; subclasses set the class attributes and ``_reset``."""

    scenario = ""
    n_actions = 5
    with_ramp = False
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 5}

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self.layout: Layout | None = None
        self.traffic: Traffic | None = None
        self.perceived: Perceived | None = None
        self.frame_sink: Any = None  # set by a recorder: anything with append(), gets one rgb frame per sub-step
        self._failed = False
        self.jit_binding: Any = None  # road_engine "jit": (sim_bridge.jit_env.JitEngine, row) that steps this env
        super().__init__(config, render_mode)

    # ---------------------------------------------------------------- config and spaces
    @classmethod
    def default_config(cls) -> dict:
        return default_config(cls.scenario)

    def configure(self, config: dict | None) -> None:
        merge_config(self.config, config)
        if self.config.get("offscreen_rendering") is None:
            self.config["offscreen_rendering"] = self.render_mode != "human"

    @property
    def n_slots(self) -> int:
        return MAIN_SLOTS + int(self.with_ramp)

    @property
    def feature_names(self) -> tuple[str, ...]:
        return feature_names(self.n_slots)

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES[: self.n_actions]

    def define_spaces(self) -> None:
        # Created once: highway-env recreates spaces at every reset, which would drop a seeded action_space.
        if self.observation_space is None:
            self.observation_space = gym.spaces.Box(-1.0, 1.0, (6 * self.n_slots,), dtype=np.float32)
            self.action_space = gym.spaces.Discrete(self.n_actions)

    # ---------------------------------------------------------------- scene helpers
    def _build_road(self, layout: Layout) -> None:
        self.layout = layout
        cfg = self.config
        self.road = make_road(
            layout.network,
            self.np_random,
            cfg["show_trajectories"],
            cfg["road_engine"],
            cfg["neighbour_vehicles_connected_lanes"],
        )
        if np.isfinite(layout.merge_end):
            # Lane end of the acceleration lane: IDM drivers (and the ego's sensors) see it and stop; it never
            # collides, so the merging ego's failure is "did not merge", not a crash.
            end = Obstacle(self.road, [layout.merge_end, layout.lanes_count * 4.0])
            end.collidable = False
            self.road.objects.append(end)
        self.traffic = Traffic(self.road, layout, self.np_random, cfg)

    def _make_ego(self, position: np.ndarray, speed: float, heading: float = 0.0) -> EgoVehicle:
        cfg = self.config
        ego = EgoVehicle(
            self.road,
            position,
            heading,
            speed,
            target_speed=cfg["ego_target_speed"],
            longitudinal=cfg["ego_longitudinal"],
            main_lanes=self.layout.lanes_count,
            target_speeds=tuple(cfg["ego_target_speeds"]),
            speed_step=cfg["ego_speed_step"],
        )
        ego.color = VehicleGraphics.EGO_COLOR  # highway-env colours by class, and the ego is an IDMVehicle subclass
        self.road.vehicles.append(ego)
        self.vehicle = ego
        return ego

    def _observe(self) -> Perceived:
        main_columns = self.layout.lanes_count + int(self._ramp_in_main_slots())
        self.perceived = observe(
            self.vehicle,
            self.road.vehicles + self.road.objects,
            self.layout,
            self.config["observation"],
            main_columns,
            self.with_ramp,
        )
        return self.perceived

    # ---------------------------------------------------------------- per-scenario hooks
    def _reset(self) -> None:
        raise NotImplementedError

    def _ramp_in_main_slots(self) -> bool:
        """Whether the ramp/acceleration-lane column counts as a lane for the six main slots."""
        return False

    def _frame_failed(self) -> bool:
        """Checked after every sub-step: a task failure other than a crash (merging: lane ran out)."""
        return False

    def _goal_reached(self) -> bool:
        """Checked at the time limit: the task is done (lane change: surviving; merge scenarios: past the area)."""
        return True

    def _merging_speed(self) -> float | None:
        """Speed of the vehicle merging from the ramp, for eq. 32 (yielding only)."""
        return None

    # ---------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        gym.Env.reset(self, seed=seed, options=options)
        if options and "config" in options:
            self.configure(options["config"])
        self.update_metadata()
        self.time = 0.0
        self.steps = 0
        self.done = False
        self._failed = False
        self._reset()
        info = {"speed": float(self.vehicle.speed), "time": 0.0}
        if self.config["road_engine"] == "jit":  # the scene is built as on stock; the compiled engine takes it over
            from sim_bridge.jit_env import attach

            return attach(self), info
        self.jit_binding = None
        perceived = self._observe()
        return perceived.obs, info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.road is None or self.vehicle is None:
            raise RuntimeError("reset() before step()")
        action = int(action)
        if not self.action_space.contains(action):
            raise ValueError(f"action {action} outside {self.action_space}")
        if self.jit_binding is not None:
            from sim_bridge.jit_env import step_single

            return step_single(self, action)
        ego: EgoVehicle = self.vehicle
        lane_changed = ego.command(action)

        cfg = self.config
        frames = int(cfg["simulation_frequency"] // cfg["policy_frequency"])
        dt = 1.0 / cfg["simulation_frequency"]
        abs_acc = []
        for _ in range(frames):
            self.road.act()
            self.road.step(dt)
            self.steps += 1
            abs_acc.append(abs(ego.action["acceleration"]))  # the acceleration applied in this sub-step
            if self.frame_sink is not None and self.render_mode == "rgb_array":
                self.frame_sink.append(self.render())
            if ego.crashed or self._frame_failed():
                self._failed = not ego.crashed
                break
        self.time += 1.0 / cfg["policy_frequency"]
        self.traffic.maintain(ego)
        perceived = self._observe()

        crashed = bool(ego.crashed)
        # Every episode lasts ``duration`` decisions unless it crashes or fails first: returns then measure how
        # fast and safely the ego drove for a fixed time, not how soon it reached a line (see docs/scenarios.md).
        terminated = crashed or self._failed
        truncated = not terminated and self.time >= cfg["duration"]
        acc = float(np.mean(abs_acc))
        # A failed task (merging: the acceleration lane ran out) is charged like a crash. The paper defines no
        # failure cost, but without one a merging ego that never merges still earns a positive return.
        reward, terms = step_reward(
            cfg["reward"],
            float(ego.speed),
            acc,
            lane_changed,
            perceived.leader_gap(ego),
            crashed or self._failed,
            self._merging_speed(),
        )
        info: dict[str, Any] = {
            "speed": float(ego.speed),
            "acceleration": acc,
            **terms,
            "collision": crashed,
            "lane_change": bool(lane_changed),
            "time": float(self.time),
        }
        if terminated or truncated:
            info["success"] = bool(truncated and self._goal_reached())
            info["failure"] = bool(self._failed)
        return perceived.obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        if self.jit_binding is not None:
            engine, k = self.jit_binding
            engine.sync_road(k)
        if self.viewer is None:
            self.viewer = EnvViewer(self)
            # highway-env skips all drawing under SDL_VIDEODRIVER=dummy; offscreen surfaces need no display.
            self.viewer.enabled = self.viewer.enabled or self.viewer.offscreen
        return super().render()
