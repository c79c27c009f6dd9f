"""The AGRL driving scenarios (paper §4) as Gymnasium environments on highway-env 1.12.

``import sim_bridge`` registers ``agrl/LaneChange-v1``, ``agrl/Yielding-v1`` and ``agrl/Merging-v1``. Observation
layout, action indices and step info follow docs/CONVENTIONS.md; docs/scenarios.md documents the config.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from msg_spec.topics import ACTION_NAMES, FEATURES_PER_VEHICLE, SAFE_ACTION  # the names' one home
from sim_bridge.observation import SLOTS, feature_names

# v1 (the calibrated scenarios of docs/scenarios.md: lanes that differ in speed, fixed-length episodes, new reward
# weights) replaced v0; v0 ids are no longer registered, so gymnasium refuses them with "deprecated, use -v1".
SCENARIOS = {"lane-change": "agrl/LaneChange-v1", "yielding": "agrl/Yielding-v1", "merging": "agrl/Merging-v1"}
_ENTRY_POINTS = {
    "agrl/LaneChange-v1": "sim_bridge.scenarios:LaneChangeEnv",
    "agrl/Yielding-v1": "sim_bridge.scenarios:YieldingEnv",
    "agrl/Merging-v1": "sim_bridge.scenarios:MergingEnv",
}

for _id, _entry in _ENTRY_POINTS.items():
    if _id not in gym.registry:
        # No TimeLimit/order-enforcing wrappers beyond gymnasium's defaults: the envs truncate themselves.
        gym.register(id=_id, entry_point=_entry)


def scenario_id(scenario: str) -> str:
    """Gymnasium id of a scenario given by short name (``lane-change``) or id."""
    if scenario in SCENARIOS:
        return SCENARIOS[scenario]
    if scenario in _ENTRY_POINTS:
        return scenario
    raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIOS)}")


def make(scenario: str, render_mode: str | None = None, **config: Any) -> gym.Env:
    """``make("lane-change", simulation_frequency=10)``: the env with config overrides (nested dicts merge)."""
    return gym.make(scenario_id(scenario), config=config, render_mode=render_mode)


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
