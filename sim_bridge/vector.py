"""Vectorised scenario environments, so that a training loop can keep both cores busy.

``make_vector_env("lane-change", 2, seed=0)`` runs two copies: the first in the calling process, the others in
worker processes (``EnvProcess``), stepped at the same time (``InlineFirstVectorEnv``); with
one env it stays in-process (``SyncVectorEnv``: no pickling, no process start).
Sub-env ``i`` is seeded with ``seed + i`` at its first reset unless ``reset(seed=...)`` says otherwise, so runs
are reproducible without the caller remembering to seed.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space

from sim_bridge.env_process import EnvProcess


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
    **config: Any,
) -> gym.vector.VectorEnv:
    """``num_envs`` copies of a scenario; worker processes when ``num_envs > 1``.

    ``config`` overrides the scenario config (e.g. ``road_engine="stock"``). ``autoreset_mode`` is gymnasium's
    (``"next_step"``: the step after a done returns the reset observation; ``"same_step"``: reset at once,
    final observation in ``info["final_obs"]``). Workers are forked (Linux).
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, not {num_envs}")
    if "context" in config:  # the start method it once took: workers are forked now, not a scenario setting
        raise TypeError("make_vector_env() no longer takes context: its workers are forked")
    mode = AutoresetMode(autoreset_mode)
    fns = [partial(make_env, scenario, seed + i, **config) for i in range(num_envs)]
    if num_envs == 1:
        envs: gym.vector.VectorEnv = SyncVectorEnv(fns, autoreset_mode=mode)
    else:
        envs = InlineFirstVectorEnv(fns, autoreset_mode=mode)
    envs.action_space.seed(seed)  # random-action baselines are reproducible too
    return envs


class InlineFirstVectorEnv(gym.vector.VectorEnv):
    """Env 0 in this process, envs 1.. each in an ``EnvProcess`` worker; a step runs all of them at once.

    Why not all in workers: the caller would only wait (2 % of a core here) while every step pays a hand-over
    to each worker and back, and a hand-over waits for the scheduler when the cores are busy. Here the caller's
    own share steps env 0, with one hand-over fewer per step. Each worker holds a one-env ``SyncVectorEnv``
    (so autoreset is gymnasium's own) behind ``EnvProcess``'s polling pipe, the training loop's one hand-over
    mechanism, rather than gymnasium's ``AsyncVectorEnv`` (blocking; no measurable difference in
    ``agrl bench sim``'s 2-vs-1 figure, where the lock step's wait dominates). Observations, rewards,
    flags and infos are those of ``SyncVectorEnv`` on the same envs (``tests/sim/test_fast_road.py``).
    """

    def __init__(self, env_fns: list, autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP) -> None:
        if len(env_fns) < 2:
            raise ValueError("InlineFirstVectorEnv needs at least two envs")
        self.local = SyncVectorEnv(env_fns[:1], autoreset_mode=autoreset_mode)
        self.remotes: list[EnvProcess] = []
        try:
            for fn in env_fns[1:]:
                self.remotes.append(EnvProcess(partial(SyncVectorEnv, [fn], autoreset_mode=autoreset_mode)))
        except BaseException:
            self.close_extras()
            raise
        self.num_envs = len(env_fns)
        self.metadata = {**self.local.metadata, "autoreset_mode": autoreset_mode}
        self.render_mode = self.local.render_mode
        self.single_observation_space = self.local.single_observation_space
        self.single_action_space = self.local.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | list | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is None or isinstance(seed, int):  # gymnasium's rule: an int seeds env i with seed + i
            seed = [None if seed is None else seed + i for i in range(self.num_envs)]
        for i, remote in enumerate(self.remotes, start=1):
            remote.reset_async(seed=seed[i : i + 1], options=options)
        results = self._gather(lambda: self.local.reset(seed=seed[:1], options=options), "reset_wait")
        return np.concatenate([obs for obs, _ in results]), _merge_all([info for _, info in results])

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict]:
        actions = np.asarray(actions)
        for i, remote in enumerate(self.remotes, start=1):
            remote.step_async(actions[i : i + 1])
        results = self._gather(lambda: self.local.step(actions[:1]), "step_wait")
        merged = tuple(np.concatenate(parts) for parts in zip(*(r[:4] for r in results), strict=True))
        return (*merged, _merge_all([r[4] for r in results]))

    def _gather(self, local: Callable[[], Any], wait: str) -> list[Any]:
        """Env 0's result, then every worker's; all replies are taken before the first error is raised, so
        a caller that goes on after an error gets each env's next answer, not a stale one."""
        results, error = [], None
        for run in [local, *(getattr(remote, wait) for remote in self.remotes)]:
            try:
                results.append(run())
            except Exception as exc:  # noqa: BLE001 - raised below, once every reply is in
                error = error or exc
        if error is not None:
            raise error
        return results

    def close_extras(self, **kwargs: Any) -> None:
        self.local.close()
        for remote in self.remotes:
            remote.close()


def _merge_all(infos: list[dict]) -> dict:
    """One-env vector-env info dicts as one for all of them, in env order."""
    merged, n = infos[0], 1
    for info in infos[1:]:
        merged, n = _merge_infos(merged, n, info, 1), n + 1
    return merged


def _merge_infos(a: dict, na: int, b: dict, nb: int) -> dict:
    """Two vector-env info dicts (arrays with ``_key`` masks) as one for ``na + nb`` envs, in env order."""
    out: dict[str, Any] = {}
    for key in [*a, *(k for k in b if k not in a)]:
        if key.startswith("_") and key[1:] in a | b:
            continue  # a mask: written with its key
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) or isinstance(vb, dict):
            out[key] = _merge_infos(va or {}, na, vb or {}, nb)
        else:
            like = va if va is not None else vb
            dtype = like.dtype if isinstance(like, np.ndarray) else np.dtype(object)

            def empty(n: int, dtype: Any = dtype) -> np.ndarray:  # what gymnasium's _add_info leaves unset
                return np.full(n, None, dtype=object) if dtype.kind == "O" else np.zeros(n, dtype=dtype)

            out[key] = np.concatenate([va if va is not None else empty(na), vb if vb is not None else empty(nb)])
        out[f"_{key}"] = np.concatenate(
            [a.get(f"_{key}", np.zeros(na, dtype=bool)), b.get(f"_{key}", np.zeros(nb, dtype=bool))]
        )
    return out
