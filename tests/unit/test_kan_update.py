"""The fused KAN training step (agrl_ros.kan_update) against the torch path (Agent.learn on the same batches).

Tolerances: the fused step sums the forward and backward in its own order (partly in float64), torch in
another, so the two agree to float32 rounding, not bit for bit. Loss and gradient norm: 1e-6 relative; mean
Q (whose terms may cancel): 1e-6 absolute. Gradients: 1e-5 of the tensor's largest entry (torch's float32
sums over the 256-sample batch carry ~1e-6 of it). After 20 Adam steps: parameters and the target to 2e-5
absolute, 0.2 % of the furthest Adam can move a parameter in 20 steps (20·lr = 1e-2): Adam divides by √v, so
an entry whose gradient is near the rounding level moves by different fractions of lr in the two paths.
Adam moments: 1e-5 of the tensor's largest entry.
"""

import subprocess
import sys

import numba
import numpy as np
import pytest
import torch

from agrl_ros.agents import Agent, build_agent
from agrl_ros.kan_update import FusedKANUpdate

SLOTS = ("ego", "leader", "left_leader", "left_follower", "right_leader", "right_follower")
FEATURES = tuple(f"{s}.{f}" for s in SLOTS for f in ("presence", "x", "y", "vx", "vy", "ax"))
ACTIONS = ("lane_left", "lane_keep", "lane_right")
CAPACITY, BATCH, STEPS = 1_000, 256, 20
PRIOR = torch.rand(len(FEATURES), generator=torch.Generator().manual_seed(7))


@pytest.fixture(autouse=True)
def one_torch_thread():
    """The torch reference on one thread: batch-256 KAN updates gain nothing from two, and on a loaded
    two-core machine two threads mostly wait on each other."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _agent(method: str, seed: int, reward_scale: float = 3.0) -> Agent:
    """A fresh agent whose replay holds CAPACITY random transitions (inputs also beyond the grid's ±1)."""
    prior = PRIOR if method == "agrl" else None
    agent = build_agent(method, FEATURES, ACTIONS, "lane-change", seed, prior=prior, buffer_size=CAPACITY)
    rng = np.random.default_rng(100 + seed)
    for _ in range(CAPACITY):
        s, s2 = (rng.uniform(-1.2, 1.2, len(FEATURES)).astype(np.float32) for _ in range(2))
        agent.observe(s, int(rng.integers(len(ACTIONS))), reward_scale * rng.normal(), s2, rng.random() < 0.1, False)
    return agent


def _pair(methods: list[str], seeds: list[int], **kwargs) -> tuple[list[Agent], list[Agent]]:
    """The same agents twice: one set for the torch path, one for the fused path."""
    return [_agent(m, s, **kwargs) for m, s in zip(methods, seeds, strict=True)], [
        _agent(m, s, **kwargs) for m, s in zip(methods, seeds, strict=True)
    ]


def _slots(step: int, n_seeds: int) -> list[np.ndarray]:
    rng = np.random.default_rng(step)
    return [rng.integers(0, CAPACITY, BATCH) for _ in range(n_seeds)]


def _assert_close_stats(fused: dict, torch_stats: dict) -> None:
    assert fused["loss"] == pytest.approx(torch_stats["loss"], rel=1e-6)
    assert fused["grad_norm"] == pytest.approx(torch_stats["grad_norm"], rel=1e-6)
    assert fused["q"] == pytest.approx(torch_stats["q"], abs=1e-6)  # a mean of Q ~ ±1 that may cancel to ~0


def _assert_same_state(reference: Agent, fused: Agent) -> None:
    named = list(reference.model.named_parameters())
    for (name, p), q, t, u in zip(
        named, fused.model.parameters(), reference.target.parameters(), fused.target.parameters(), strict=True
    ):
        np.testing.assert_allclose(q.detach().numpy(), p.detach().numpy(), rtol=0, atol=2e-5, err_msg=name)
        np.testing.assert_allclose(u.numpy(), t.numpy(), rtol=0, atol=2e-5, err_msg=f"target {name}")
        mine, theirs = fused.optimizer.state[q], reference.optimizer.state[p]
        for key in ("exp_avg", "exp_avg_sq"):
            scale = float(theirs[key].abs().max())
            np.testing.assert_allclose(mine[key], theirs[key], rtol=0, atol=1e-5 * scale, err_msg=f"{key} {name}")
        assert float(mine["step"]) == float(theirs["step"])
    assert fused.update_count == reference.update_count


def _run_both(reference: list[Agent], fused_agents: list[Agent], fused: FusedKANUpdate, steps: int) -> None:
    for step in range(steps):
        slots = _slots(step, len(reference))
        expected = [agent.learn(s) for agent, s in zip(reference, slots, strict=True)]
        got = fused.update([agent.replay.gather(s) for agent, s in zip(fused_agents, slots, strict=True)])
        for g, e in zip(got, expected, strict=True):
            _assert_close_stats(g, e)


@pytest.mark.parametrize("method", ["kan-idrl", "agrl-uniform-pa", "agrl"])
def test_gradient_equals_autograd(method):
    reference, fused_agents = _pair([method], [0])
    fused = FusedKANUpdate(fused_agents)
    slots = _slots(0, 1)[0]
    agent = reference[0]
    batch = agent.replay.gather(slots)
    with torch.no_grad():
        q_next = agent.target(batch.next_obs).max(-1).values
    y = batch.reward + agent.config.gamma * (1.0 - batch.terminated) * q_next
    q = agent.model(batch.obs).gather(-1, batch.action.unsqueeze(-1)).squeeze(-1)
    loss = torch.nn.functional.mse_loss(q, y)
    loss.backward()
    grads, stats = fused.gradients([fused_agents[0].replay.gather(slots)])
    assert stats[0]["loss"] == pytest.approx(loss.item(), rel=1e-6)
    for name, p in agent.model.named_parameters():
        scale = float(p.grad.abs().max())
        assert scale > 0, name
        np.testing.assert_allclose(grads[0][name], p.grad.numpy(), rtol=0, atol=1e-5 * scale, err_msg=name)
    assert fused_agents[0].update_count == 0  # gradients() changes nothing
    assert all(not state or float(state["step"]) == 0 for state in fused_agents[0].optimizer.state.values())


@pytest.mark.parametrize("method", ["kan-idrl", "agrl-uniform-pa", "agrl"])
def test_one_seed_follows_agent_learn_for_20_steps(method):
    reference, fused_agents = _pair([method], [0])
    fused = FusedKANUpdate(fused_agents)
    _run_both(reference, fused_agents, fused, STEPS)
    _assert_same_state(reference[0], fused_agents[0])


def test_three_seeds_with_different_weights_follow_their_own_agent_learn():
    seeds = [0, 1, 2]
    reference, fused_agents = _pair(["agrl"] * 3, seeds)
    first = [p.detach().clone() for p in fused_agents[0].model.parameters()]
    second = list(fused_agents[1].model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(first, second, strict=True))  # the seeds differ
    fused = FusedKANUpdate(fused_agents)
    _run_both(reference, fused_agents, fused, STEPS)
    for r, f in zip(reference, fused_agents, strict=True):
        _assert_same_state(r, f)


def test_a_seed_gets_the_same_bits_alone_as_beside_others():
    together = [_agent("agrl-uniform-pa", s) for s in (0, 1, 2)]
    alone = [_agent("agrl-uniform-pa", s) for s in (0, 1, 2)]
    threads = min(2, numba.config.NUMBA_NUM_THREADS)  # seeds in parallel where the machine allows
    fused_together, fused_alone = FusedKANUpdate(together, threads), [FusedKANUpdate([a]) for a in alone]
    for step in range(3):
        slots = _slots(step, 3)
        out = fused_together.update([a.replay.gather(s) for a, s in zip(together, slots, strict=True)])
        for k, (agent, update) in enumerate(zip(alone, fused_alone, strict=True)):
            assert update.update([agent.replay.gather(slots[k])])[0] == out[k]
    for a, b in zip(together, alone, strict=True):
        for p, q in zip(a.model.parameters(), b.model.parameters(), strict=True):
            assert torch.equal(p, q)


def test_clipping_engages_on_large_rewards_and_matches_torch():
    reference, fused_agents = _pair(["agrl"], [3], reward_scale=1_000.0)
    fused = FusedKANUpdate(fused_agents)
    slots = _slots(0, 1)[0]
    norm = fused.gradients([fused_agents[0].replay.gather(slots)])[1][0]["grad_norm"]
    assert norm > 10 * reference[0].config.grad_clip  # clipping scales this gradient down by > 10×
    _run_both(reference, fused_agents, fused, 5)
    _assert_same_state(reference[0], fused_agents[0])


def test_save_and_load_after_fused_steps_continue_identically_on_the_torch_path(tmp_path):
    (agent,) = fused_agents = [_agent("agrl", 4)]
    fused = FusedKANUpdate(fused_agents)
    for step in range(5):
        slots = _slots(step, 1)[0]
        fused.update([agent.replay.gather(slots)])
    path = agent.save(tmp_path / "policy.pt")
    loaded = Agent.load(path)
    assert loaded.update_count == 5
    for p, q in zip(agent.model.parameters(), loaded.model.parameters(), strict=True):
        assert torch.equal(p, q)
        assert float(loaded.optimizer.state[q]["step"]) == 5
    for step in range(5, 8):  # the adopted agent's torch path and the loaded agent: the same computation
        slots = _slots(step, 1)[0]
        assert agent.learn(slots) == loaded.learn(slots)
    for p, q in zip(agent.model.parameters(), loaded.model.parameters(), strict=True):
        assert torch.equal(p, q)
    for p, q in zip(agent.target.parameters(), loaded.target.parameters(), strict=True):
        assert torch.equal(p, q)
    fused.update([agent.replay.gather(_slots(8, 1)[0])])  # torch's steps landed in the fused vectors
    assert agent.update_count == 9
    assert all(float(s["step"]) == 9 for s in agent.optimizer.state.values())


def test_the_decision_engine_sees_the_fused_weights():
    (agent,) = fused_agents = [_agent("agrl", 5)]
    fused = FusedKANUpdate(fused_agents)
    for step in range(3):
        fused.update([agent.replay.gather(_slots(step, 1)[0])])
    states = np.random.default_rng(0).uniform(-1, 1, (16, len(FEATURES))).astype(np.float32)
    with torch.no_grad():
        expected = agent.model(torch.from_numpy(states)).numpy()
    np.testing.assert_allclose(agent.policy.engine.q_values(states), expected, rtol=1e-5, atol=1e-6)


def test_agents_it_cannot_update_are_refused():
    with pytest.raises(TypeError, match="PAE-KAN"):
        FusedKANUpdate([build_agent("dueling", FEATURES, ACTIONS, "lane-change", 0, buffer_size=10)])
    plain, gated = (
        build_agent(m, FEATURES, ACTIONS, "lane-change", 0, buffer_size=10) for m in ("agrl-wo-pa", "agrl-uniform-pa")
    )
    with pytest.raises(ValueError, match="differs"):
        FusedKANUpdate([plain, gated])
    with pytest.raises(ValueError, match="at least one"):
        FusedKANUpdate([])


def test_the_kernel_is_loaded_from_the_cache_in_a_new_process():
    code = (
        "import agrl_ros.kan_update_kernel as k; s = k.update_kernel.stats; "
        "print(s.cache_hits.total(), s.cache_misses.total())"
    )
    hits, misses = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout.split()
    assert (int(hits), int(misses)) == (1, 0), "this process compiled the kernel; a new one only loads it"


def test_a_seed_adopted_again_by_a_smaller_group_continues_where_it_was():
    reference, fused_agents = _pair(["agrl"] * 3, [0, 1, 2])
    _run_both(reference, fused_agents, FusedKANUpdate(fused_agents), 4)
    fewer = FusedKANUpdate(fused_agents[:2])  # seed 2 finished: the group shrinks, the others go on
    _run_both(reference[:2], fused_agents[:2], fewer, 4)
    for r, f in zip(reference, fused_agents, strict=True):
        _assert_same_state(r, f)


def test_gather_takes_what_stacked_replay_batches_hold():
    agents = [_agent("kan-idrl", s) for s in (0, 1)]
    fused = FusedKANUpdate(agents)
    slots = _slots(0, 2)
    direct, stacked = fused.gather(slots), fused.stack([a.replay.gather(i) for a, i in zip(agents, slots, strict=True)])
    for a, b in zip(direct.arrays(), stacked.arrays(), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
