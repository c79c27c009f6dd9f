"""Vectorised scenario environments, so that a training loop can keep both cores busy.

``make_vector_env("lane-change", 2, seed=0)`` runs two copies: the first in the calling process, the others in
worker processes (``EnvProcess``), stepped at the same time (``InlineFirstVectorEnv``); with
one env it stays in-process (``SyncVectorEnv``: no pickling, no process start).
Sub-env ``i`` is seeded with ``seed + i`` at its first reset unless ``reset(seed=...)`` says otherwise, so runs
are reproducible without the caller remembering to seed.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space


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


class EnvProcess:
    """An env stepped in a child process, so that its caller can compute while it steps.

    ``EnvProcess(partial(make_env, "lane-change", road_engine="fast"))``: the child is forked (no re-import,
    ~10 ms) and builds its env with ``factory()``, so it runs exactly the env the caller would have run
    in-process: same seeds, same results. ``step_async(action)`` sends the action and returns at once;
    ``step_wait()`` returns what ``env.step`` returned. ``reset``, ``step`` and ``close`` are the env's.
    ``feature_names`` / ``action_names`` (and ``unwrapped``, which carries them) are read once at start, where
    the env has them. An exception in the child is raised again in the caller.
    """

    def __init__(self, factory: Callable[[], Any]) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self._pipe, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_env_process_main, args=(child, self._pipe, factory), daemon=True, name="env-process"
        )
        self._process.start()
        child.close()
        self._pending = True  # the child's first message: the env's names, or why it could not be built
        self.feature_names, self.action_names = self._answer()
        self.unwrapped = self  # what training.env_names reads

    def _answer(self) -> Any:
        """The pending reply (the child's exception raised here); it is taken even then, so the next one is
        the next command's."""
        _await(self._pipe)
        status, value = self._pipe.recv()
        self._pending = False
        if status == "error":
            raise RuntimeError(f"env process: {value}")
        return value

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        self.reset_async(seed=seed, options=options)
        return self.reset_wait()

    def reset_async(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> None:
        self._send("reset", (seed, options))

    def reset_wait(self) -> tuple[Any, dict]:
        return self._wait()

    def step_async(self, action: int) -> None:
        self._send("step", action)

    def step_wait(self) -> tuple[Any, float, bool, bool, dict]:
        return self._wait()

    def _send(self, command: str, arg: Any) -> None:
        if self._pending:
            raise RuntimeError("env process: the previous reset/step has not been waited for")
        self._pipe.send((command, arg))
        self._pending = True

    def _wait(self) -> Any:
        if not self._pending:
            raise RuntimeError("env process: nothing to wait for")
        return self._answer()

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict]:
        self.step_async(action)
        return self.step_wait()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the child: a pending answer and the close are each given ``timeout`` s, then it is killed."""
        if self._process.is_alive():
            try:
                if not self._pending or self._pipe.poll(timeout):  # a child stuck in a step is killed below
                    if self._pending:
                        self._pipe.recv()
                    self._pipe.send(("close", None))
                    self._pipe.poll(timeout)
            except (BrokenPipeError, EOFError, OSError):
                pass
            self._pending = False
            self._process.join(timeout=timeout)
            if self._process.is_alive():
                self._process.kill()
                self._process.join()
        self._pipe.close()


SPIN_S = 0.005  # how long a side of EnvProcess polls before it blocks (a step is ~4 ms, the caller's turn less)


def _await(pipe: Any) -> None:
    """Poll ``pipe`` for up to ``SPIN_S``, yielding the core to anything else runnable, before a blocking recv.

    A blocked reader is woken by the scheduler, ~0.1–0.2 ms per hand-over on this VM; each decision has two.
    Polling costs nothing where the core is free, and ``sched_yield`` hands it over where it is not.
    """
    deadline = time.perf_counter() + SPIN_S
    while not pipe.poll(0) and time.perf_counter() < deadline:
        os.sched_yield()


def _env_process_main(pipe: Any, callers_end: Any, factory: Callable[[], Any]) -> None:
    """The child of ``EnvProcess``: build the env, then answer reset/step/close until told to stop."""
    import signal
    import traceback

    callers_end.close()  # the fork copied it: closed here, the caller's exit (even a kill) ends recv with EOF
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle; it closes this process
    try:
        env = factory()
        names = (getattr(env.unwrapped, "feature_names", None), getattr(env.unwrapped, "action_names", None))
        pipe.send(("ok", tuple(None if n is None else tuple(n) for n in names)))
    except BaseException:
        pipe.send(("error", traceback.format_exc()))
        return
    try:
        while True:
            try:
                _await(pipe)
                command, arg = pipe.recv()
            except EOFError:  # the caller went away
                return
            try:
                if command == "step":
                    pipe.send(("ok", env.step(arg)))
                elif command == "reset":
                    seed, options = arg
                    pipe.send(("ok", env.reset(seed=seed, options=options)))
                else:
                    pipe.send(("ok", None))
                    return
            except Exception:
                pipe.send(("error", traceback.format_exc()))
    finally:
        env.close()


class EpisodeEnvs:
    """A scenario env in-process and (``apart=True``) a copy in a child process; each episode runs on one.

    For a loop that starts every episode with ``reset(seed=...)``: that reset fixes the whole episode (the
    scenarios rebuild road, traffic and RNG from the seed; ``tests/sim/test_training_overlap.py`` checks it), so
    which copy runs an episode changes nothing but the wall clock. The child lets the caller compute while
    the env steps (``step_async`` / ``step_wait``); the in-process env has no hand-over, which is what wins on
    a machine whose cores are all busy (each hand-over then waits for the scheduler). ``pick`` chooses per
    episode: with both copies, one episode on each, then the one with the lower recent time per decision,
    measuring the other again after ``probe_every`` episodes, as the machine's load changes; each probe the
    other copy loses doubles the wait before the next (up to ``MAX_BACKOFF`` times), one it wins resets it.
    """

    WINDOW = 5  # recent episodes per copy that the choice looks at
    MAX_BACKOFF = 8  # a probe that loses doubles the interval to the next, up to this many times probe_every

    def __init__(
        self, scenario: str, config: dict[str, Any], local: bool = True, apart: bool = True, probe_every: int = 10
    ) -> None:
        if not (local or apart):
            raise ValueError("EpisodeEnvs needs at least one of the two copies")
        self.local = make_env(scenario, **config) if local else None
        self.apart = EnvProcess(partial(make_env, scenario, **config)) if apart else None
        self.probe_every = probe_every
        self._times: dict[bool, list[tuple[float, int]]] = {False: [], True: []}  # apart? -> (seconds, decisions)
        self._episodes = 0  # episodes that could overlap: the ones the choice is about
        self._measure = True
        self._interval = self._next_probe = probe_every  # probes back off while the choice holds
        self._probed: bool | None = None  # the copy the last episode probed (True: the child)
        names = self.local if self.local is not None else self.apart
        self.unwrapped = names.unwrapped  # feature_names, action_names

    def _rate(self, apart: bool) -> float:
        recent = self._times[apart][-self.WINDOW :]
        return sum(t for t, _ in recent) / max(1, sum(n for _, n in recent))

    def pick(self, overlap: bool = True) -> tuple[Any, bool]:
        """(env for the next episode, whether it is the child process).

        ``overlap=False`` says the caller has nothing to compute while the env steps this episode (no update
        yet, say): the in-process env then has no rival (no hand-over to pay), and the episode's time is not
        recorded, so that the choice between copies only compares episodes that can overlap.
        """
        self._measure = overlap
        if self.local is None or self.apart is None:
            return (self.local, False) if self.apart is None else (self.apart, True)
        if not overlap:
            return self.local, False
        episode, self._episodes = self._episodes, self._episodes + 1
        if episode < 2:
            return (self.apart, True) if episode else (self.local, False)
        best = self._rate(True) < self._rate(False)
        if self._probed is not None:  # the last episode probed the other copy: did it win?
            longest = self.MAX_BACKOFF * self.probe_every
            self._interval = self.probe_every if best == self._probed else min(2 * self._interval, longest)
            self._next_probe, self._probed = episode + self._interval, None
        if episode >= self._next_probe:
            best = self._probed = not best
        return (self.apart, True) if best else (self.local, False)

    def record(self, apart: bool, seconds: float, decisions: int) -> None:
        """The wall time of the picked episode's decisions on one copy (what ``pick`` compares)."""
        if not self._measure:
            return
        self._times[apart].append((seconds, decisions))
        del self._times[apart][: -self.WINDOW]

    def close(self) -> None:
        for env in (self.local, self.apart):
            if env is not None:
                env.close()
