"""The AGRL driving scenarios (paper §4) as Gymnasium environments on highway-env 1.12.

``import sim_bridge`` registers ``agrl/LaneChange-v1``, ``agrl/Yielding-v1`` and ``agrl/Merging-v1`` (or, without
the import, ``gym.make("sim_bridge:agrl/LaneChange-v1")``: Gymnasium ≥ 1.0 has no plugin entry points, it imports
the module named before the colon). Observation
layout, action indices and step info follow docs/CONVENTIONS.md; docs/scenarios.md documents the config.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from msg_spec.topics import ACTION_NAMES, FEATURES_PER_VEHICLE, SAFE_ACTION  # the names' one home
from sim_bridge.observation import SLOTS, feature_names
from sim_bridge.registration import ENTRY_POINTS, SCENARIOS, episode_decisions, register_envs

# v1 (the calibrated scenarios of docs/scenarios.md: lanes that differ in speed, fixed-length episodes, new reward
# weights) replaced v0; v0 ids are no longer registered, so gymnasium refuses them with "deprecated, use -v1".
register_envs()


def scenario_id(scenario: str) -> str:
    """Gymnasium id of a scenario given by short name (``lane-change``) or id."""
    if scenario in SCENARIOS:
        return SCENARIOS[scenario]
    if scenario in ENTRY_POINTS:
        return scenario
    raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIOS)}")


def make(scenario: str, render_mode: str | None = None, **config: Any) -> gym.Env:
    """``make("lane-change", simulation_frequency=10)``: the env with config overrides (nested dicts merge).

    Its TimeLimit is the episode length of this config (a ``duration`` override moves it with the env's own end).
    """
    from sim_bridge.config import default_config

    env_id = scenario_id(scenario)
    name = next(k for k, v in SCENARIOS.items() if v == env_id)
    steps = episode_decisions({**default_config(name), **config})
    return gym.make(env_id, config=config, render_mode=render_mode, max_episode_steps=steps)


__all__ = [
    "ACTION_NAMES",
    "FEATURES_PER_VEHICLE",
    "SAFE_ACTION",
    "SCENARIOS",
    "SLOTS",
    "feature_names",
    "make",
    "scenario_id",
]
