"""Vectorised scenario environments, so that a training loop can keep both cores busy.

``make_vector_env("lane-change", 2, seed=0)`` runs two copies in worker processes (gymnasium's
``AsyncVectorEnv``); with one env it stays in-process (``SyncVectorEnv``: no pickling, no process start).
Sub-env ``i`` is seeded with ``seed + i`` at its first reset unless ``reset(seed=...)`` says otherwise, so runs
are reproducible without the caller remembering to seed.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv


class _SeedOnFirstReset(gym.Wrapper):
    """Use a fixed seed for the first reset that comes without one (later resets continue that RNG)."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self._first_seed: int | None = seed

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is None:
            seed = self._first_seed
        self._first_seed = None
        return self.env.reset(seed=seed, options=options)


def make_env(scenario: str, seed: int | None = None, **config: Any) -> gym.Env:
    """One scenario env (``sim_bridge.make``), seeded at its first reset when ``seed`` is given."""
    import sim_bridge  # late: the scenarios package imports this module's siblings

    env = sim_bridge.make(scenario, **config)
    return env if seed is None else _SeedOnFirstReset(env, seed)


def make_vector_env(
    scenario: str,
    num_envs: int,
    seed: int,
    *,
    autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    context: str | None = None,
    **config: Any,
) -> gym.vector.VectorEnv:
    """``num_envs`` copies of a scenario; worker processes when ``num_envs > 1``.

    ``config`` overrides the scenario config (e.g. ``road_engine="stock"``). ``autoreset_mode`` is gymnasium's
    (``"next_step"``: the step after a done returns the reset observation; ``"same_step"``: reset at once,
    final observation in ``info["final_obs"]``). ``context`` is the multiprocessing start method (default:
    the platform's).
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, not {num_envs}")
    mode = AutoresetMode(autoreset_mode)
    fns = [partial(make_env, scenario, seed + i, **config) for i in range(num_envs)]
    if num_envs == 1:
        envs: gym.vector.VectorEnv = SyncVectorEnv(fns, autoreset_mode=mode)
    else:
        envs = AsyncVectorEnv(fns, context=context, autoreset_mode=mode)
    envs.action_space.seed(seed)  # random-action baselines are reproducible too
    return envs
