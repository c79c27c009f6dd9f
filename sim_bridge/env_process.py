"""One env stepped in a child process, so that its caller can compute while it steps.

The training loop's one hand-over mechanism: ``sim_bridge.vector`` runs its worker envs through it, and
``agrl_ros.overlap`` steps an episode's env through it while the update runs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any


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


def can_fork_a_child() -> bool:
    """Whether an ``EnvProcess`` can start here: fork exists (Linux) and this process may have children (a
    daemonic one, e.g. a pool worker of some libraries, may not)."""
    import multiprocessing as mp
    import sys

    return sys.platform.startswith("linux") and not mp.current_process().daemon


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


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
