"""The training loop's speed-ups change nothing: the env in its own process and the update run while it steps
give the same episodes and the same weights, bit for bit, as the plain step → observe → learn loop."""

import csv
from functools import partial

import numpy as np
import pytest
import torch

from agrl_ros.checkpoint import load_checkpoint
from agrl_ros.overlap import EpisodeEnvs, loop_env, online_q, plan_learn
from agrl_ros.replay import ReplayBuffer
from agrl_ros.training import train
from sim_bridge.env_process import EnvProcess
from sim_bridge.vector import make_env

pytestmark = pytest.mark.processes  # real CLI / env-child processes: not in scripts/test --quick

SMALL = {"buffer_size": 2_000, "batch_size": 16, "learning_starts": 16}
ENV = {"road_engine": "fast"}


def _run(tmp_path, monkeypatch, method: str, env_process: str):
    monkeypatch.setenv("AGRL_ENV_PROCESS", env_process)
    out = tmp_path / f"{method}-{env_process}"
    train(
        "lane-change",
        method,
        0,
        out,
        episodes=50,
        env_config=ENV,
        max_steps=120,
        progress=False,
        tensorboard=False,
        **SMALL,
    )
    with open(out / "episodes.csv", newline="") as f:
        rows = [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]
    return rows, load_checkpoint(out / "last.pt").model.state_dict()


@pytest.mark.parametrize("method", ["dueling", "rnd"])  # rnd: an intrinsic bonus, so every update waits
def test_env_process_and_early_updates_change_nothing(tmp_path, monkeypatch, method):
    """In-process only, child only, and both (episodes on either copy): the same run, bit for bit."""
    rows_inline, weights_inline = _run(tmp_path, monkeypatch, method, "0")
    assert int(rows_inline[-1]["updates"]) > 50 and len(rows_inline) >= 3  # "auto" runs episodes on both copies
    for setting in ("1", "auto"):
        rows, weights = _run(tmp_path, monkeypatch, method, setting)
        assert rows == rows_inline, setting
        assert weights.keys() == weights_inline.keys()
        assert all(torch.equal(weights[k], weights_inline[k]) for k in weights_inline), setting


@pytest.mark.parametrize(
    ("method", "buffer_size"), [("ddqn", 2_000), ("agrl-uniform-pa", 2_000), ("icm", 2_000), ("ddqn", 24)]
)  # 24: the ring wraps
def test_online_pass_before_the_transition_is_stored_changes_nothing(method, buffer_size):
    """``online_q`` on a batch that holds the coming transition, then observe and learn: the update's bits."""
    import sim_bridge
    from agrl_ros.agents import build_agent
    from agrl_ros.training import env_names

    features, actions = env_names(sim_bridge.make("lane-change", **ENV))
    config = {**SMALL, "buffer_size": buffer_size}
    agents = [build_agent(method, features, actions, "lane-change", 3, **config) for _ in range(2)]
    rng, n = np.random.default_rng(0), len(features)
    transitions = [
        (rng.normal(size=n), int(rng.integers(3)), float(rng.normal()), rng.normal(size=n)) for _ in range(40)
    ]
    for obs, action, reward, next_obs in transitions:
        slots = [plan_learn(agent) for agent in agents]
        if slots[0] is None:
            for agent in agents:
                agent.observe(obs, action, reward, next_obs, False, False)
            continue
        slots[0][0] = slots[1][0] = agents[0].replay.pos  # the batch reads the slot this transition fills
        q = online_q(agents[1], slots[1], obs, action)
        for agent in agents:
            agent.observe(obs, action, reward, next_obs, False, False)
        plain, early = agents[0].learn(slots[0]), agents[1].learn(slots[1], online_q=q)
        assert plain == early
    assert agents[0].update_count > 20
    for a, b in zip(agents[0].model.state_dict().values(), agents[1].model.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_an_episode_is_fixed_by_its_reset_seed():
    """What lets EpisodeEnvs run any episode on either copy: history before reset(seed) changes nothing."""
    import sim_bridge

    def trace(env, seed):
        out = [env.reset(seed=seed)[0].tobytes()]
        for action in [1, 2, 1, 0, 1, 1]:
            obs, reward, terminated, truncated, _ = env.step(action)
            out.append((obs.tobytes(), reward, terminated, truncated))
            if terminated or truncated:
                break
        return out

    for scenario in sorted(sim_bridge.SCENARIOS):
        fresh, used = sim_bridge.make(scenario, **ENV), sim_bridge.make(scenario, **ENV)
        trace(used, 11)
        used.reset()
        used.step(1)
        assert trace(fresh, 5) == trace(used, 5), scenario


def test_episode_envs_pick_the_faster_copy_and_probe_the_other():
    envs = EpisodeEnvs("lane-change", ENV, probe_every=4)
    try:
        assert [envs.pick()[1] for _ in range(2)] == [False, True]  # one episode on each first
        envs.record(False, 1.0, 10)
        envs.record(True, 0.5, 10)  # the child was faster
        assert [envs.pick()[1] for _ in range(3)] == [True, True, False]  # episode 4 probes the other
    finally:
        envs.close()


def test_episode_envs_back_off_probes_that_lose_and_skip_episodes_without_overlap():
    envs = EpisodeEnvs("lane-change", ENV, probe_every=2)
    try:
        assert not envs.pick(overlap=False)[1]  # nothing to compute meanwhile: in-process, and not counted
        envs.record(False, 100.0, 1)  # (ignored: an episode that could not overlap)
        picks = []
        for _ in range(20):
            apart = envs.pick()[1]
            picks.append(apart)
            envs.record(apart, 0.5 if apart else 1.0, 10)  # the child is always faster
        probes = [i for i, apart in enumerate(picks) if not apart]
        # episode 0 measures the in-process copy, 2 is the first probe; each lost probe doubles the wait to the
        # next, counted from the episode after it: 4 episodes (-> 7), then 8 (-> 16), then 16
        assert probes == [0, 2, 7, 16], picks
        assert not envs.pick(overlap=False)[1]
    finally:
        envs.close()


def test_loop_env_follows_the_setting(monkeypatch):
    for setting, local, apart in (("0", True, False), ("1", False, True), ("auto", True, True)):
        monkeypatch.setenv("AGRL_ENV_PROCESS", setting)
        envs = loop_env("yielding", ENV)
        assert (envs.local is not None, isinstance(envs.apart, EnvProcess)) == (local, apart), setting
        assert len(envs.unwrapped.feature_names) == 42
        envs.close()


def test_env_process_steps_the_same_env_and_reports_its_errors():
    import sim_bridge

    local, apart = sim_bridge.make("merging", **ENV), EnvProcess(partial(make_env, "merging", **ENV))
    try:
        a, b = local.reset(seed=3)[0], apart.reset(seed=3)[0]
        np.testing.assert_array_equal(a, b)
        for action in [1, 3, 4, 1, 0, 2]:
            ra, rb = local.step(action), apart.step(action)
            np.testing.assert_array_equal(ra[0], rb[0])
            assert ra[1:4] == rb[1:4]
        with pytest.raises(RuntimeError, match="env process"):
            apart.step(99)  # not an action: the child's exception comes back
        apart.step_async(1)  # still serving after an error; close() collects a pending step
        with pytest.raises(RuntimeError, match="not been waited for"):
            apart.step_async(1)  # one command at a time: a second would pair each answer with the wrong call
    finally:
        local.close()
        apart.close()


def test_replay_sample_is_gather_of_draw():
    a, b = ReplayBuffer(100, 3, seed=5), ReplayBuffer(100, 3, seed=5)
    for buffer in (a, b):
        rng = np.random.default_rng(0)
        for _ in range(40):
            buffer.add(rng.normal(size=3), 1, 0.5, rng.normal(size=3), False, False)
    for _ in range(3):
        sampled, drawn = a.sample(8), b.gather(b.draw(8))
        np.testing.assert_array_equal(sampled.index, drawn.index)
        assert torch.equal(sampled.obs, drawn.obs)


def test_env_process_ends_when_its_caller_is_killed(tmp_path):
    """No orphan: a killed training run's env child sees its pipe close and exits."""
    import os
    import subprocess
    import sys
    import time

    script = (
        "import os, signal\nfrom functools import partial\n"
        "from sim_bridge.env_process import EnvProcess\nfrom sim_bridge.vector import make_env\n"
        "env = EnvProcess(partial(make_env, 'lane-change', road_engine='fast'))\nenv.reset(seed=0)\n"
        "print(env._process.pid, flush=True)\nos.kill(os.getpid(), signal.SIGKILL)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    child = int(done.stdout.split()[0])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{child}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":  # exited; reaping is up to the container's init
                    return
        except FileNotFoundError:
            return
        time.sleep(0.1)
    os.kill(child, 9)
    raise AssertionError("the env child outlived its killed caller")
