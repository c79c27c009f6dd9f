"""The update overlapped with the env step: same results as step → observe → learn, less wall clock.

A training decision is an env step (~4 ms) then an update (~5–7 ms), one after the other. With a second core
the env can step in a child process (``sim_bridge.env_process.EnvProcess``) while the update runs, wherever
the update does not need the transition being made. ``LearnerEnv.step`` hides all of that: it returns what
``env.step`` returns plus the update's statistics, and computes exactly what

    next_obs, reward, terminated, truncated, info = env.step(action)
    agent.observe(obs, action, reward, next_obs, terminated, truncated)
    stats = agent.learn()

computes — same random draws, same arithmetic, same bits (``tests/sim/test_training_overlap.py``).
"""

from __future__ import annotations

import os
import sys
import time
from functools import partial
from typing import Any

import numpy as np
from torch import Tensor

from agrl_ros.agents import Agent
from sim_bridge.env_process import EnvProcess, can_fork_a_child, cores


def _make_env(scenario: str, **config: Any):  # -> gym.Env
    import sim_bridge  # late: agrl_ros must import without the scenarios (e.g. the decision node)

    return sim_bridge.make(scenario, **config)


# ---- which replay slots the next update reads, and what it needs ------------------------------------------
def _size_after_observe(agent: Agent) -> int:
    return min(len(agent.replay) + 1, agent.replay.capacity)


def updates_begin(agent: Agent) -> bool:
    """Whether the buffer will hold a batch after the next ``observe``: from then on every decision has an
    update (``learn`` or at least its online pass) to do while the env steps."""
    cfg = agent.config
    return _size_after_observe(agent) >= max(cfg.batch_size, cfg.learning_starts)


def plan_learn(agent: Agent) -> np.ndarray | None:
    """The replay slots of the ``learn()`` that follows the next ``observe``, drawn now; None if none then.

    Same draw, same RNG as ``learn()`` itself would make (nothing else draws from the replay's RNG), so
    ``learn(slots)`` after the ``observe`` computes exactly what ``observe``; ``learn()`` does.
    """
    if not updates_begin(agent) or (agent.step_count + 1) % agent.config.train_every:
        return None
    return agent.replay.draw(agent.config.batch_size, _size_after_observe(agent))


def learns_without_next(agent: Agent, slots: np.ndarray) -> bool:
    """Whether ``learn(slots)`` may run before the next ``observe``: it reads neither the slot that the next
    transition will fill (or overwrite) nor, with an intrinsic bonus, state that ``observe`` updates."""
    return agent.intrinsic is None and not bool((slots == agent.replay.pos).any())


def online_q(agent: Agent, slots: np.ndarray, obs: np.ndarray, action: int) -> Tensor:
    """Q(s, a) of ``learn(slots)``'s batch before the next transition (from ``obs``, taking ``action``) is
    stored: its s and a are known already, only r, s' and done wait for the env. Passed to
    ``learn(slots, online_q=...)`` after the ``observe``: the same tensors, the same graph."""
    import torch

    rows, actions = agent.replay.obs[slots], agent.replay.action[slots]
    pending = slots == agent.replay.pos
    rows[pending], actions[pending] = obs, action  # the casts of ReplayBuffer.add
    q_all = agent.model(torch.from_numpy(rows))
    return q_all.gather(-1, torch.from_numpy(actions).unsqueeze(-1)).squeeze(-1)


# ---- the two copies of the env ------------------------------------------------------------------------------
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
        self.local = _make_env(scenario, **config) if local else None
        self.apart = EnvProcess(partial(_make_env, scenario, **config)) if apart else None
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


def loop_env(scenario: str, env_config: dict[str, Any] | None = None) -> EpisodeEnvs:
    """The loop's env: in-process and, with a second core, a copy in a child process.

    ``AGRL_ENV_PROCESS=0`` keeps only the in-process env, ``=1`` only the child (where fork exists), ``auto``
    (default) both, each episode on whichever has been faster lately. No child inside a daemonic process
    (it may not have children) or where fork is missing.
    """
    setting = os.environ.get("AGRL_ENV_PROCESS", "auto")
    child = can_fork_a_child() and (setting == "1" or (setting == "auto" and cores() >= 2))
    try:
        return EpisodeEnvs(scenario, env_config or {}, local=not (child and setting == "1"), apart=child)
    except (OSError, RuntimeError) as exc:  # e.g. no process left to fork: the in-process env does the same
        print(f"training: env process unavailable ({exc}); stepping the env in-process", file=sys.stderr)
        return EpisodeEnvs(scenario, env_config or {}, apart=False)


class LearnerEnv:
    """An episode env whose ``step`` also stores the transition and runs the agent's update.

    ``reset(seed)`` starts an episode on the copy ``EpisodeEnvs.pick`` chooses; ``step(obs, action)`` returns
    ``(next_obs, reward, terminated, truncated, info, stats)``, ``stats`` being ``Agent.learn``'s (None when no
    update was due). On the child copy the update runs while the env steps; if it needs the coming transition,
    its online pass (``online_q``) still does.
    """

    def __init__(self, envs: EpisodeEnvs, agent: Agent) -> None:
        self.envs, self.agent = envs, agent
        self._env: Any = None
        self._in_child = False
        self._start, self._steps = 0.0, 0

    def reset(self, seed: int) -> tuple[np.ndarray, dict]:
        self._finish()
        self._env, self._in_child = self.envs.pick(overlap=updates_begin(self.agent))
        self._start, self._steps = time.perf_counter(), 0
        return self._env.reset(seed=seed)

    def step(self, obs: np.ndarray, action: int) -> tuple[np.ndarray, float, bool, bool, dict, dict | None]:
        agent, env = self.agent, self._env
        slots = plan_learn(agent)
        stats, early_q = None, None
        if self._in_child and slots is not None:
            env.step_async(action)
            if learns_without_next(agent, slots):
                stats = agent.learn(slots)
            else:
                early_q = online_q(agent, slots, obs, action)
            next_obs, reward, terminated, truncated, info = env.step_wait()
        else:
            next_obs, reward, terminated, truncated, info = env.step(action)
        agent.observe(obs, action, reward, next_obs, terminated, truncated)
        if stats is None and slots is not None:
            stats = agent.learn(slots, online_q=early_q)
        self._steps += 1
        return next_obs, reward, terminated, truncated, info, stats

    def _finish(self) -> None:
        """The last episode's time per decision, for the choice of copy."""
        if self._env is not None and self._steps:
            self.envs.record(self._in_child, time.perf_counter() - self._start, self._steps)
        self._env = None

    def close(self) -> None:
        self._finish()
        self.envs.close()
