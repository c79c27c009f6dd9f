"""The jit engine's environments: ``road_engine="jit"`` on any scenario env, and ``JitVectorEnv`` (K envs per call).

A reset builds the scene with the scenario's own Python code on a stock ``Road`` (so the initial state and the
random numbers it draws are stock's), then ``import_road`` copies it into the engine's arrays. Steps run
compiled (``sim_bridge.jit_kernels``) on the arrays only; the road's highway-env objects are left as they were at
the reset until ``sync_road`` writes the state back (``render`` does). Observation, reward, termination and info
keys are those of ``AgrlEnv.step``; sim_bridge.metrics.EpisodeMetrics reads them unchanged.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from sim_bridge.jit_kernels import observe_batch, step_batch, step_scratch
from sim_bridge.jit_state import (
    I_COLLISION,
    I_FAILURE,
    I_LANE_CHANGE,
    I_SPEED,
    I_SUCCESS,
    I_TERMINATED,
    I_TIME,
    I_TRUNCATED,
    INFO_FLOATS,
    N_VEH,
    NP_,
    STEPS,
    Batch,
    Tables,
    build_tables,
    export_road,
    import_road,
    scenario_params,
)

SPARE = 4  # entity slots beyond vehicles_count: the ego, the ramp vehicle, the lane end, one spare


class JitEngine:
    """The compiled state of K scenario envs (``AgrlEnv`` instances of one scenario and config)."""

    def __init__(self, envs: list[Any]) -> None:
        self.envs = envs
        self.tables: Tables | None = None
        self.params = np.zeros(NP_)
        self.bands = np.zeros((1, 2))
        self.batch: Batch | None = None
        self.rngs: Any = None
        self.scratch: tuple[np.ndarray, ...] = ()

    def load(self, k: int) -> np.ndarray:
        """Import env ``k``'s freshly reset scene; returns its observation (a view into the batch)."""
        from numba.typed import List  # lazy: numba's import is only paid by the jit engine

        env = self.envs[k]
        params, bands = scenario_params(env)
        if self.tables is None:
            self.tables = build_tables(env.road.network, env.layout, env.config["neighbour_vehicles_connected_lanes"])
            self.params, self.bands = params, bands
            capacity = int(env.config["vehicles_count"]) + SPARE
            self.batch = Batch(len(self.envs), capacity, env.observation_space.shape[0])
            self.scratch = step_scratch(self.tables.as_tuple()[0].shape[0], capacity)
            self.rngs = List([e.np_random for e in self.envs])
        elif not (np.array_equal(params, self.params, equal_nan=True) and np.array_equal(bands, self.bands)):
            raise ValueError("the envs of one jit engine must share their scenario and config")
        import_road(self.batch, k, env.road, self.tables, float(env.time), int(env.steps))
        self.rngs[k] = env.np_random  # a seeded reset makes a new Generator
        observe_batch(
            self.tables.as_tuple(),
            self.params,
            self.batch.f,
            self.batch.iv,
            self.batch.env_i,
            np.array([k], dtype=np.int64),
            self.batch.obs,
        )
        return self.batch.obs[k]

    def step(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Step every env with ``active[k]``; results in ``batch.obs``, ``batch.reward``, ``batch.info``."""
        b = self.batch
        step_batch(
            self.tables.as_tuple(),
            self.params,
            self.bands,
            b.f,
            b.iv,
            b.env_f,
            b.env_i,
            self.rngs,
            actions,
            active,
            b.obs,
            b.reward,
            b.info,
            self.scratch,
        )

    def info(self, k: int) -> dict[str, Any]:
        """Env k's last step info, as ``AgrlEnv.step`` gives it."""
        row = self.batch.info[k]
        info: dict[str, Any] = {key: float(row[i]) for key, i in INFO_FLOATS}
        info["collision"] = bool(row[I_COLLISION])
        info["lane_change"] = bool(row[I_LANE_CHANGE])
        info["time"] = float(row[I_TIME])
        if row[I_TERMINATED] or row[I_TRUNCATED]:
            info["success"] = bool(row[I_SUCCESS])
            info["failure"] = bool(row[I_FAILURE])
        return info

    def vehicles(self, k: int) -> int:
        """Number of vehicles on env k's road now."""
        return int(self.batch.env_i[k, N_VEH])

    def sync_road(self, k: int) -> None:
        """Write env k's state into its road's highway-env objects (for rendering or inspection)."""
        env = self.envs[k]
        export_road(self.batch, k, env.road, self.tables)
        env.time, env.steps = float(self.batch.env_f[k, 0]), int(self.batch.env_i[k, STEPS])


def attach(env: Any) -> np.ndarray:
    """Called by ``AgrlEnv.reset`` on ``road_engine="jit"``: load the new scene, return the observation."""
    if env.jit_binding is None:
        env.jit_binding = (JitEngine([env]), 0)
    engine, k = env.jit_binding
    return engine.load(k).copy()


def step_single(env: Any, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
    """``AgrlEnv.step`` of an env with its own engine (a batch of one)."""
    engine, k = env.jit_binding
    if engine.envs != [env]:
        raise RuntimeError("this env is stepped by its JitVectorEnv")
    actions = np.array([action], dtype=np.int64)
    engine.step(actions, np.ones(1, dtype=np.bool_))
    row = engine.batch.info[0]
    env.time = float(row[I_TIME])
    return (
        engine.batch.obs[0].copy(),
        float(engine.batch.reward[0]),
        bool(row[I_TERMINATED]),
        bool(row[I_TRUNCATED]),
        engine.info(0),
    )


class JitVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` envs of one scenario stepped in one compiled call (Gymnasium's vector API).

    ``reset(seed=[s0, s1, ...])`` (or an int s: s, s+1, ...) seeds each env; env i's episodes are those of the
    single env ``sim_bridge.make(scenario, road_engine="jit")`` reset with the same seed (and later resets
    without one). ``step(actions[K])`` returns obs [K, F] float32, rewards [K] float64, terminated [K],
    truncated [K] and infos: each step-info key of ``AgrlEnv.step`` as an array [K] with its ``_key`` mask
    (``success``/``failure`` only where an episode ended). Autoreset is gymnasium's ``next_step``: the step after
    an env's episode ends resets it (its reward 0, its infos ``speed`` and ``time`` only).
    """

    def __init__(self, scenario: str, num_envs: int, seed: int | None = None, **config: Any) -> None:
        import sim_bridge

        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, not {num_envs}")
        config = {**config, "road_engine": "jit"}
        self.envs = [sim_bridge.make(scenario, **config).unwrapped for _ in range(num_envs)]
        self.engine = JitEngine(self.envs)
        for k, env in enumerate(self.envs):
            env.jit_binding = (self.engine, k)
        self.num_envs = num_envs
        first = self.envs[0]
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}
        self._seed = seed
        self._needs_reset = np.zeros(num_envs, dtype=np.bool_)
        self._obs = np.zeros((num_envs, *self.single_observation_space.shape), dtype=np.float32)
        self.autoreset_seconds = 0.0  # spent in step() on autoresets (the scene is built in Python)

    def reset(self, *, seed: int | list | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + k for k in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} envs")
        speed, time = np.zeros(self.num_envs), np.zeros(self.num_envs)
        for k, (env, s) in enumerate(zip(self.envs, seeds, strict=True)):
            self._obs[k], info = env.reset(seed=s, options=options)
            speed[k], time[k] = info["speed"], info["time"]
        self._needs_reset[:] = False
        every = np.ones(self.num_envs, dtype=np.bool_)
        return self._obs.copy(), {"speed": speed, "_speed": every, "time": time, "_time": every.copy()}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions).astype(np.int64).reshape(self.num_envs)
        n = self.single_action_space.n
        if actions.min() < 0 or actions.max() >= n:
            raise ValueError(f"actions {actions.tolist()} outside Discrete({n})")
        resetting = self._needs_reset
        active = ~resetting
        b = self.engine.batch
        self.engine.step(actions, active)
        obs, rewards, info = b.obs.copy(), b.reward.copy(), b.info.copy()
        if resetting.any():
            start = time.perf_counter()
            for k in np.flatnonzero(resetting):
                obs[k], reset_info = self.envs[k].reset()
                rewards[k] = 0.0
                info[k] = 0.0
                info[k, I_TIME] = reset_info["time"]
                info[k, I_SPEED] = reset_info["speed"]
            self.autoreset_seconds += time.perf_counter() - start
        columns = info.T  # views into this step's own copy
        terminated = (columns[I_TERMINATED] != 0) & active
        truncated = (columns[I_TRUNCATED] != 0) & active
        done = terminated | truncated
        self._needs_reset = done.copy()  # the infos hand out done as masks
        every = np.ones(self.num_envs, dtype=np.bool_)
        infos: dict[str, Any] = {"speed": columns[I_SPEED], "_speed": every}
        for key, i in INFO_FLOATS[1:]:
            infos[key], infos[f"_{key}"] = columns[i], active
        infos["collision"], infos["_collision"] = columns[I_COLLISION] != 0, active
        infos["lane_change"], infos["_lane_change"] = columns[I_LANE_CHANGE] != 0, active
        infos["time"], infos["_time"] = columns[I_TIME], every
        infos["success"], infos["_success"] = columns[I_SUCCESS] != 0, done
        infos["failure"], infos["_failure"] = columns[I_FAILURE] != 0, done
        return obs, rewards, terminated, truncated, infos

    def vehicles(self) -> np.ndarray:
        """Vehicles on each env's road now."""
        return self.engine.batch.env_i[:, N_VEH].copy()

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()
