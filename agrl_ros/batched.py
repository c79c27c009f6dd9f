"""S independent training runs of one method and scenario in one process (``agrl train --seeds 0-15``).

Each seed is the run ``agrl train --seed s`` would make: its own agent (weights from ``torch.manual_seed(s)``,
its own ε schedule, exploration and replay RNGs), its own env and episode seeds (``seeds.episode_seed``), its
own run directory, CSV, checkpoints and resume point. What is shared is the per-call cost: the envs are
stepped together (half of them in a child process when there are two cores), and the updates of every seed
that is due run in one call (``SeedUpdates``) — for the KAN methods one fused compiled step for all seeds
(``agrl_ros.kan_update``), for DQN, Double DQN, Dueling DQN and SimHash one stacked torch step for all seeds
(``agrl_ros.mlp_update``), for RND and ICM (whose intrinsic networks train too) each seed's own ``Agent.learn``.

Per seed, the order of work is a single run's: act, env step, observe, learn. Seeds draw from their own RNGs
only, so interleaving them changes nothing: on the torch update path each seed's episodes and weights equal
its single run's bit for bit (``tests/sim/test_batched.py``). On the fused path a seed's arithmetic does not
depend on the other seeds in the call (S seeds equal S batches of one, bit for bit) and stays within float32
rounding of the torch path (``tests/unit/test_kan_update.py``, ``tests/unit/test_mlp_update.py``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agrl_ros.agents import Agent
from agrl_ros.hyperparams import method_spec, scenario_config
from agrl_ros.run_log import RunLog
from agrl_ros.seeds import episode_seed
from agrl_ros.training import LAST, episode_row, run_meta, run_summary, start_agent, warn_if_no_updates

UPDATE_PATHS = ("auto", "torch", "fused")


# ---- the envs of all seeds ----------------------------------------------------------------------------------
class EnvGroup:
    """Several scenario envs driven by one list of commands, so that a child process can hold a share of them.

    A command is ``(i, action, reset_seed)``: step env ``i`` with ``action``; if the step ends its episode and
    ``reset_seed`` is not None, reset it with that seed at once (the next episode's first observation comes back
    with the step, saving a round trip). ``(i, None, seed)`` only resets.
    """

    def __init__(self, scenario: str, config: dict[str, Any], indices: list[int]) -> None:
        import sim_bridge

        self.envs = {i: sim_bridge.make(scenario, **config) for i in indices}
        first = next(iter(self.envs.values()))
        self.unwrapped = first.unwrapped  # feature_names, action_names (what training.env_names reads)

    def step(self, commands: list[tuple[int, int | None, int | None]]) -> list[tuple]:
        out = []
        for i, action, reset_seed in commands:
            env = self.envs[i]
            if action is None:
                out.append((env.reset(seed=reset_seed)[0],))
                continue
            next_obs, reward, terminated, truncated, info = env.step(action)
            first = env.reset(seed=reset_seed)[0] if (terminated or truncated) and reset_seed is not None else None
            out.append((next_obs, reward, terminated, truncated, info, first))
        return out

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


class JitEnvGroup:
    """``EnvGroup``'s commands on the compiled engine: every env of the group stepped in one call
    (``sim_bridge.jit_env.JitEngine``); a reset still builds its scene with the scenario's own code."""

    def __init__(self, scenario: str, config: dict[str, Any], n: int) -> None:
        from sim_bridge.jit_env import JitVectorEnv

        self.vector = JitVectorEnv(scenario, n, **config)
        self.unwrapped = self.vector.envs[0]

    def step(self, commands: list[tuple[int, int | None, int | None]]) -> list[tuple]:
        from sim_bridge.jit_state import I_TERMINATED, I_TIME, I_TRUNCATED

        envs, engine = self.vector.envs, self.vector.engine
        out: dict[int, tuple] = {}
        actions, active = np.zeros(len(envs), dtype=np.int64), np.zeros(len(envs), dtype=np.bool_)
        for i, action, reset_seed in commands:
            if action is None:
                out[i] = (envs[i].reset(seed=reset_seed)[0],)
            else:
                actions[i], active[i] = action, True
        if active.any():
            engine.step(actions, active)
        for i, action, reset_seed in commands:
            if action is None:
                continue
            row = engine.batch.info[i]
            envs[i].time = float(row[I_TIME])  # what AgrlEnv.step keeps of a compiled step
            terminated, truncated = bool(row[I_TERMINATED]), bool(row[I_TRUNCATED])
            result = (engine.batch.obs[i].copy(), float(engine.batch.reward[i]), terminated, truncated, engine.info(i))
            first = envs[i].reset(seed=reset_seed)[0] if (terminated or truncated) and reset_seed is not None else None
            out[i] = (*result, first)
        return [out[c[0]] for c in commands]

    def close(self) -> None:
        self.vector.close()


class SeedEnvs:
    """The S seeds' envs: the first half in this process, the rest (with two cores) in one child process that
    steps its share while this process steps its own (``sim_bridge.env_process.EnvProcess``); on the jit engine
    all of them in this process, stepped by one compiled call."""

    def __init__(self, scenario: str, config: dict[str, Any], n: int, child: bool) -> None:
        from sim_bridge.env_process import EnvProcess

        if config.get("road_engine") == "jit":  # one compiled call steps them all: no child needed
            self.local, self.remote, self.split = JitEnvGroup(scenario, config, n), None, n
            self.unwrapped = self.local.unwrapped
            return
        split = (n + 1) // 2 if child and n > 1 else n
        self.local = EnvGroup(scenario, config, list(range(split)))
        self.remote = EnvProcess(partial(EnvGroup, scenario, config, list(range(split, n)))) if split < n else None
        self.split = split
        self.unwrapped = self.local.unwrapped

    def step(self, commands: list[tuple[int, int | None, int | None]]) -> dict[int, tuple]:
        mine = [c for c in commands if c[0] < self.split]
        theirs = [c for c in commands if c[0] >= self.split]
        if theirs and self.remote is not None:
            self.remote.step_async(theirs)
        results = dict(zip((c[0] for c in mine), self.local.step(mine), strict=True))
        if theirs and self.remote is not None:
            results.update(zip((c[0] for c in theirs), self.remote.step_wait(), strict=True))
        return results

    def close(self) -> None:
        self.local.close()
        if self.remote is not None:
            self.remote.close()


def child_process_wanted(n: int) -> bool:
    """A child process for half the envs when there are two cores and fork (``AGRL_ENV_PROCESS=0``: never)."""
    from sim_bridge.env_process import can_fork_a_child, cores

    return n >= 2 and os.environ.get("AGRL_ENV_PROCESS", "auto") != "0" and can_fork_a_child() and cores() >= 2


# ---- the updates of all seeds ---------------------------------------------------------------------------------
MLP_FUSED_INTRINSIC = (None, "simhash")  # SimHash only adds a count bonus; RND and ICM train networks too


def fused_kind(method: str) -> str | None:
    """Which fused step ``method`` has: ``kan`` (``kan_update``), ``mlp`` (``mlp_update``) or None."""
    spec = method_spec(method)
    if spec.backbone == "kan":
        return "kan"
    if spec.intrinsic in MLP_FUSED_INTRINSIC:
        return "mlp"
    return None


def resolve_update(update: str, method: str) -> str:
    """``auto``: the fused step where the method has one (the KAN methods; DQN, Double DQN, Dueling DQN,
    SimHash), torch otherwise (RND, ICM); ``AGRL_UPDATE`` overrides."""
    update = os.environ.get("AGRL_UPDATE") or update
    if update not in UPDATE_PATHS:
        raise ValueError(f"unknown update path {update!r}; choose from {UPDATE_PATHS}")
    kind = fused_kind(method)
    if update == "fused" and kind is None:
        raise ValueError(f"no fused update for {method!r} (its intrinsic module trains networks of its own)")
    if update == "auto":
        return "fused" if kind is not None and _fused_available(kind) else "torch"
    return update


def _fused_available(kind: str) -> bool:
    try:
        if kind == "kan":
            import agrl_ros.kan_update  # noqa: F401
        else:
            import agrl_ros.mlp_update  # noqa: F401
    except ImportError:
        return False
    return True


class SeedUpdates:
    """Every due seed's update in one call: ``learn(agents)`` → one stats dict (or None) per agent, in order."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._fused: Any = None
        self._members: tuple[int, ...] = ()

    def learn(self, agents: list[Agent]) -> list[dict[str, float] | None]:
        due = [a for a in agents if a.learn_due()]
        if not due:
            return [None] * len(agents)
        if self.path == "torch":
            stats = {id(a): a.learn() for a in due}
        else:
            fused = self._fused_for(due)
            slots = [a.replay.draw(a.config.batch_size) for a in due]  # Agent.learn's draw
            stats = dict(zip((id(a) for a in due), fused.update(fused.gather(slots)), strict=True))
        return [stats.get(id(a)) for a in agents]

    def _fused_for(self, due: list[Agent]) -> Any:
        """The fused step over exactly the due agents, rebuilt when that set changes (a seed finished). The
        agents' torch parameters and Adam state are views of its arrays, so nothing needs handing back."""
        members = tuple(id(a) for a in due)
        if members != self._members:
            if fused_kind(due[0].method) == "kan":
                from agrl_ros.kan_update import FusedKANUpdate as Fused
            else:
                from agrl_ros.mlp_update import StackedMLPUpdate as Fused

            self._fused, self._members = Fused(due), members
        return self._fused


# ---- one seed's run -------------------------------------------------------------------------------------------
@dataclass
class SeedRun:
    index: int
    seed: int
    out: Path
    agent: Agent
    log: RunLog
    episode: int  # the episode being played
    episodes: int
    max_steps: int | None
    wall_offset: float
    obs: np.ndarray | None = None
    metrics: Any = None
    losses: list[float] = field(default_factory=list)
    explored: int = 0
    epsilon: float = 0.0

    @property
    def finished(self) -> bool:
        """Read at an episode's end (and at the start): a run stops there, never within an episode."""
        spent = self.max_steps is not None and self.agent.step_count >= self.max_steps
        return self.episode >= self.episodes or spent

    def begin(self, obs: np.ndarray) -> None:
        from sim_bridge.metrics import EpisodeMetrics

        self.obs, self.metrics, self.losses, self.explored = obs, EpisodeMetrics(), [], 0
        self.epsilon = self.agent.epsilon


def train_seeds(
    scenario: str,
    method: str,
    seeds: list[int],
    outs: list[str | os.PathLike],
    episodes: int | None = None,
    prior: str | os.PathLike | None = None,
    resume: bool = False,
    env_config: dict[str, Any] | None = None,
    checkpoint_every: int = 10,
    max_steps: int | None = None,
    progress: bool = True,
    tensorboard: bool = True,
    update: str = "auto",
    profile: dict[str, float] | None = None,
    variant: str | None = None,
    **overrides: Any,
) -> list[dict[str, Any]]:
    """``training.train`` for every seed at once; ``outs[i]`` is seed ``seeds[i]``'s run directory.

    Returns one summary per seed, as ``train`` does. ``update``: ``torch`` (each seed's ``Agent.learn``, the
    reference), ``fused`` (the KAN methods' compiled step, the MLP methods' stacked step) or ``auto`` (fused
    where the method has one). A CSV row's ``wall_s`` is the batch's
    wall clock: the seeds share it. ``profile``, if given, receives the seconds spent in ``act``, ``env`` and
    ``update`` (what ``agrl bench train --seeds`` splits a decision into). ``variant``: as ``train``'s.
    """
    if len(seeds) != len(outs) or len(set(seeds)) != len(seeds):
        raise ValueError("train_seeds needs one run directory per seed and no seed twice")
    torch.set_num_threads(1)
    path = resolve_update(update, method)
    episodes = int(episodes if episodes is not None else scenario_config(scenario).episodes)
    env_config = env_config or {}
    envs = SeedEnvs(scenario, env_config, len(seeds), child_process_wanted(len(seeds)))
    runs: list[SeedRun] = []
    bar = None
    try:
        for i, (seed, out) in enumerate(zip(seeds, outs, strict=True)):
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            meta = run_meta(scenario, method, seed, episodes, max_steps, prior, env_config, overrides, variant)
            meta.update(update=path, batched_seeds=list(seeds))
            last = out / LAST
            agent, done, wall = start_agent(last if resume else None, scenario, method, seed, prior, envs, overrides)
            log = RunLog(out, meta, done, episodes, progress=False, tensorboard=tensorboard)
            runs.append(SeedRun(i, seed, out, agent, log, done, episodes, max_steps, wall))
        if progress:
            from tqdm import tqdm

            left = sum(max(0, r.episodes - r.episode) for r in runs if not r.finished)
            bar = tqdm(total=left, desc=f"{method} {scenario} {len(runs)} seeds", unit="ep", dynamic_ncols=True)
        _loop(runs, envs, SeedUpdates(path), checkpoint_every, bar, profile)
    finally:
        if bar is not None:
            bar.total = bar.n  # runs that spent their decision budget end before their episode count
            bar.close()
        envs.close()
        for run in runs:
            run.log.close()
    for r in runs:
        warn_if_no_updates(r.agent)
    return [run_summary(r.out, r.log, r.agent) for r in runs]


def _loop(
    runs: list[SeedRun],
    envs: SeedEnvs,
    updates: SeedUpdates,
    checkpoint_every: int,
    bar: Any,
    profile: dict[str, float] | None,
) -> None:
    start = time.perf_counter()
    spent = {"act": 0.0, "env": 0.0, "update": 0.0}
    clock = time.perf_counter
    active = [r for r in runs if not r.finished]
    first = envs.step([(r.index, None, episode_seed(r.seed, r.episode)) for r in active])
    for r in active:
        r.begin(first[r.index][0])
    while active:
        t0 = clock()
        decisions = [r.agent.act(r.obs, explore=True) for r in active]
        for r, d in zip(active, decisions, strict=True):
            r.log.decision(r.agent.step_count, r.episode, d)
        commands = [
            (r.index, d.action, episode_seed(r.seed, r.episode + 1) if r.episode + 1 < r.episodes else None)
            for r, d in zip(active, decisions, strict=True)
        ]
        t1 = clock()
        results = envs.step(commands)
        t2 = clock()
        for r, d in zip(active, decisions, strict=True):
            next_obs, reward, terminated, truncated, info, _ = results[r.index]
            r.agent.observe(r.obs, d.action, reward, next_obs, terminated, truncated)
            r.metrics.add(reward, info)
            r.explored += d.explored
            r.obs = next_obs
        for r, stats in zip(active, updates.learn([r.agent for r in active]), strict=True):
            if stats is not None:
                r.losses.append(stats["loss"])
        t3 = clock()
        spent["act"], spent["env"], spent["update"] = (
            spent["act"] + t1 - t0,
            spent["env"] + t2 - t1,
            spent["update"] + t3 - t2,
        )
        for r in list(active):
            _, _, terminated, truncated, _, first_obs = results[r.index]
            if terminated or truncated:
                _end_episode(r, checkpoint_every, time.perf_counter() - start)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(collisions=sum(x.log.collisions for x in runs))
                if r.finished:
                    active.remove(r)  # a budget ends a run at an episode's end, as in a single run
                else:
                    r.begin(first_obs)
    if profile is not None:
        profile.update(spent)


def _end_episode(run: SeedRun, checkpoint_every: int, elapsed: float) -> None:
    row = episode_row(run.episode, run.metrics.summary(), run.agent, run.epsilon, run.explored)
    row["wall_s"] = round(run.wall_offset + elapsed, 2)
    row["loss"] = round(float(np.mean(run.losses)), 6) if run.losses else ""
    run.log.episode(row, float(np.mean(run.losses)) if run.losses else None)
    run.episode += 1
    if run.episode % checkpoint_every == 0 or run.finished:
        run.agent.save(run.out / LAST, extra={"episodes_done": run.episode, "wall_s": row["wall_s"]})
        run.log.checkpoint()
