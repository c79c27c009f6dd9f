"""The jit engine (road_engine "jit") against stock highway-env: one step from imported states, whole episodes,
the batched env against the single one, and the state round trip.

Small sizes here; ``python -m sim_bridge.jit_check --states 10000 --episodes 200`` is the full comparison
(docs/fast_sim.md). The whole-episode rates use the ``fast`` engine as the reference: it is bit-identical to
stock (tests/sim/test_fast_road.py) and 3-7x quicker, which keeps these tests short.
"""

from __future__ import annotations

import numpy as np
import pytest

import sim_bridge
from sim_bridge.jit_check import _jit_state, _road_state, episode_pair, main, one_step_states, summarise_episodes
from sim_bridge.jit_env import JitEngine, JitVectorEnv
from sim_bridge.jit_state import export_road

SCENARIOS = sorted(sim_bridge.SCENARIOS)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_one_step_from_imported_stock_states(scenario: str) -> None:
    result = one_step_states(scenario, 40, first_seed=3)
    assert result["states"] == 40
    assert result["disagreements"] == []
    assert result["max_difference_agreeing"] <= 1e-6


# Episodes per policy: ~20 per scenario; lane change's keep and expert drive the full 200 decisions, so fewer.
EPISODES = {
    ("lane-change", "keep"): 3,
    ("lane-change", "expert"): 3,
    ("lane-change", "random"): 10,
}


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("policy", ["keep", "random", "expert"])
def test_whole_episodes_within_reference_ci(scenario: str, policy: str) -> None:
    n = EPISODES.get((scenario, policy), 7)
    pairs = [episode_pair(scenario, policy, 500 + seed, reference="fast") for seed in range(n)]
    summary = summarise_episodes(pairs)
    for key in ("return", "success", "collision"):
        assert summary[key]["within"], (key, summary[key])
    assert summary["diverged"] == 0, summary["first_divergence"]
    assert summary["matching_episodes"] == n


def _run(env, seed: int, actions: list[int]) -> list[tuple]:
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        trace.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            trace.append(env.reset()[0])  # the next episode continues the env's generator
    return trace


def test_vector_env_equals_single_envs() -> None:
    seeds, steps = [5, 9, 11], 90
    rng = np.random.default_rng(0)
    actions = rng.integers(5, size=(steps, len(seeds)))
    vector = JitVectorEnv("merging", len(seeds))
    obs, info = vector.reset(seed=seeds)
    assert obs.shape == (3, 36) and obs.dtype == np.float32 and info["_time"].all()
    singles = [sim_bridge.make("merging", road_engine="jit") for _ in seeds]
    expected = [env.reset(seed=s)[0] for env, s in zip(singles, seeds, strict=True)]
    np.testing.assert_array_equal(obs, np.array(expected))
    pending = [False] * len(seeds)
    episodes_ended = 0
    for t in range(steps):
        obs, rewards, terminated, truncated, infos = vector.step(actions[t])
        for k, env in enumerate(singles):
            if pending[k]:  # next_step autoreset: this step reset env k
                np.testing.assert_array_equal(obs[k], env.reset()[0])
                assert rewards[k] == 0.0 and not terminated[k] and not truncated[k]
                pending[k] = False
                continue
            o, r, te, tr, info = env.step(int(actions[t, k]))
            np.testing.assert_array_equal(obs[k], o)
            assert (rewards[k], terminated[k], truncated[k]) == (r, te, tr)
            for key, value in info.items():
                assert infos[f"_{key}"][k] and infos[key][k] == value, key
            pending[k] = te or tr
            episodes_ended += pending[k]
    assert episodes_ended >= 3  # the autoreset path ran
    vector.close()


def test_vector_env_rejects_bad_input() -> None:
    vector = JitVectorEnv("yielding", 2, seed=0)
    vector.reset()
    with pytest.raises(ValueError, match="outside Discrete"):
        vector.step([0, 7])
    with pytest.raises(ValueError, match="2 envs"):
        vector.reset(seed=[1, 2, 3])
    vector.close()


def test_state_round_trip_through_a_road() -> None:
    env = sim_bridge.make("yielding", road_engine="stock")
    env.reset(seed=4)
    for _ in range(8):
        env.step(1)
    u = env.unwrapped
    engine = JitEngine([u])
    engine.load(0)
    before = _road_state(u.road)
    c, d = _jit_state(engine)
    np.testing.assert_array_equal(c, before[0])
    assert d == before[1]
    for _ in range(20):  # spawns and removals happen: the export creates and drops vehicles
        engine.step(np.array([1]), np.ones(1, dtype=np.bool_))
    export_road(engine.batch, 0, u.road, engine.tables)
    after, jit_after = _road_state(u.road), _jit_state(engine)
    np.testing.assert_array_equal(after[0], jit_after[0])
    assert after[1] == jit_after[1]
    assert not np.array_equal(after[0][0], before[0][0])  # the ego moved


def test_render_syncs_the_road() -> None:
    env = sim_bridge.make("lane-change", road_engine="jit", render_mode="rgb_array")
    env.reset(seed=1)
    x0 = float(env.unwrapped.vehicle.position[0])
    env.step(1)
    frame = env.render()
    assert frame is not None and frame.ndim == 3
    assert float(env.unwrapped.vehicle.position[0]) > x0 + 10.0
    env.close()


def test_bad_engine_and_arguments() -> None:
    with pytest.raises(ValueError, match="road_engine must be one of"):
        sim_bridge.make("lane-change", road_engine="warp")
    assert main(["--episodes", "1"]) == 2


def _borrowed_arguments() -> list[tuple[str, str, set[str]]]:
    """(function, what it borrows, its parameters) for every ``_borrowed(...)`` call in the jit kernels."""
    import ast
    import inspect

    import sim_bridge.jit_kernels as kernels

    found = []
    for node in ast.walk(ast.parse(inspect.getsource(kernels))):
        if isinstance(node, ast.FunctionDef):
            params = {a.arg for a in node.args.args}
            for call in ast.walk(node):
                if isinstance(call, ast.Call) and getattr(call.func, "id", "") == "_borrowed":
                    found.append((node.name, ast.unparse(call.args[0]), params))
    return found


def test_kernels_borrow_only_what_their_caller_holds() -> None:
    """A borrowed array has no reference count, so it must outlive the call: an argument (or a part of one)
    does; an array made in the kernel does not (next test), and the loop would write into freed heap."""
    found = _borrowed_arguments()
    assert len(found) >= 20, "the step kernel's borrows were found"
    for function, argument, params in found:
        root = argument.split("[", 1)[0]
        assert root in params, f"{function} borrows {argument}, which is not one of its arguments"


def test_numba_frees_a_borrowed_local_at_its_last_use() -> None:
    """Why the rule above: the next allocation gets the memory of a local that was only borrowed from."""
    from numba import njit

    from sim_bridge.jit_kernels import _borrowed

    @njit
    def reused(n: int) -> bool:
        owner = np.empty(n)
        view = _borrowed(owner)
        other = np.empty(n)
        return view.ctypes.data == other.ctypes.data

    @njit
    def held(n: int) -> bool:
        owner = np.empty(n)
        view = _borrowed(owner)
        other = np.empty(n)
        owner[0] = 0.0  # a use after the allocation keeps the owner alive
        return view.ctypes.data == other.ctypes.data

    assert reused(64) and not held(64)


def test_step_rejects_scratch_of_another_size() -> None:
    vector = JitVectorEnv("merging", 2)
    vector.reset(seed=1)
    engine = vector.engine
    engine.scratch = tuple(a[:-1] if a.ndim == 1 else a for a in engine.scratch)
    with pytest.raises(ValueError, match="scratch does not fit"):
        engine.step(np.zeros(2, np.int64), np.ones(2, np.bool_))
    vector.close()
