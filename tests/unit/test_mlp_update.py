"""The stacked MLP training step (agrl_ros.mlp_update) against the torch path (Agent.learn on the same batches).

Tolerances: the stacked step writes the backward pass out by hand and sums it in its own order, autograd in
another, so the two agree to float32 rounding, not bit for bit. Loss and gradient norm: 1e-5 relative; mean
Q (whose terms may cancel): 1e-5 absolute. After 20 Adam steps: parameters and the target to 2e-5 absolute,
0.2 % of the furthest Adam can move a parameter in 20 steps (20·lr = 1e-2): Adam divides by √v, so an entry
whose gradient is near the rounding level moves by different fractions of lr in the two paths. Adam moments:
1e-5 of the tensor's largest entry. Between S seeds in one call and S one-seed calls: bit for bit.
"""

import numpy as np
import pytest
import torch

from agrl_ros.agents import Agent, build_agent
from agrl_ros.mlp_update import StackedMLPUpdate

SLOTS = ("ego", "leader", "left_leader", "left_follower", "right_leader", "right_follower")
FEATURES = tuple(f"{s}.{f}" for s in SLOTS for f in ("presence", "x", "y", "vx", "vy", "ax"))
ACTIONS = ("lane_left", "lane_keep", "lane_right")
CAPACITY, BATCH, STEPS = 1_000, 256, 20


@pytest.fixture(autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _agent(method: str, seed: int, reward_scale: float = 3.0) -> Agent:
    """A fresh agent whose replay holds CAPACITY random transitions."""
    agent = build_agent(method, FEATURES, ACTIONS, "lane-change", seed, buffer_size=CAPACITY)
    rng = np.random.default_rng(100 + seed)
    for _ in range(CAPACITY):
        s, s2 = (rng.uniform(-1.2, 1.2, len(FEATURES)).astype(np.float32) for _ in range(2))
        agent.observe(s, int(rng.integers(len(ACTIONS))), reward_scale * rng.normal(), s2, rng.random() < 0.1, False)
    return agent


def _slots(step: int, n_seeds: int) -> list[np.ndarray]:
    rng = np.random.default_rng(step)
    return [rng.integers(0, CAPACITY, BATCH) for _ in range(n_seeds)]


def _assert_same_state(reference: Agent, stacked: Agent) -> None:
    named = list(reference.model.named_parameters())
    for (name, p), q, t, u in zip(
        named, stacked.model.parameters(), reference.target.parameters(), stacked.target.parameters(), strict=True
    ):
        np.testing.assert_allclose(q.detach().numpy(), p.detach().numpy(), rtol=0, atol=2e-5, err_msg=name)
        np.testing.assert_allclose(u.numpy(), t.numpy(), rtol=0, atol=2e-5, err_msg=f"target {name}")
        mine, theirs = stacked.optimizer.state[q], reference.optimizer.state[p]
        for key in ("exp_avg", "exp_avg_sq"):
            scale = float(theirs[key].abs().max())
            np.testing.assert_allclose(mine[key], theirs[key], rtol=0, atol=1e-5 * scale, err_msg=f"{key} {name}")
        assert float(mine["step"]) == float(theirs["step"])


def _state(agent: Agent) -> list[torch.Tensor]:
    """Everything an update changes, as copies."""
    out = [p.detach().clone() for p in agent.model.parameters()]
    out += [t.detach().clone() for t in agent.target.parameters()]
    for p in agent.model.parameters():
        state = agent.optimizer.state[p]
        out += [state["exp_avg"].clone(), state["exp_avg_sq"].clone(), state["step"].clone()]
    return out


@pytest.mark.parametrize("method", ["dueling", "dqn", "ddqn", "simhash"])
def test_stacked_update_equals_agent_learn(method: str) -> None:
    """(a) 20 consecutive stacked updates of 3 seeds stay within rounding of each seed's Agent.learn."""
    seeds = [0, 1, 2]
    reference = [_agent(method, s) for s in seeds]
    stacked_agents = [_agent(method, s) for s in seeds]
    update = StackedMLPUpdate(stacked_agents)
    for step in range(STEPS):
        slots = _slots(step, len(seeds))
        expected = [agent.learn(slots=idx) for agent, idx in zip(reference, slots, strict=True)]
        got = update.update(update.gather(slots))
        for mine, theirs in zip(got, expected, strict=True):
            assert mine.keys() == theirs.keys()
            assert mine["loss"] == pytest.approx(theirs["loss"], rel=1e-5)
            assert mine["grad_norm"] == pytest.approx(theirs["grad_norm"], rel=1e-5)
            assert mine["q"] == pytest.approx(theirs["q"], abs=1e-5)
            if "intrinsic" in theirs:
                assert mine["intrinsic"] == pytest.approx(theirs["intrinsic"], rel=1e-6)
    for ref, agent in zip(reference, stacked_agents, strict=True):
        assert agent.update_count == ref.update_count == STEPS
        _assert_same_state(ref, agent)


@pytest.mark.parametrize("method", ["dueling", "ddqn"])
def test_seed_does_not_depend_on_its_neighbours(method: str) -> None:
    """(b) S=3 in one call equals three one-seed calls, bit for bit, stats included."""
    seeds = [3, 4, 5]
    together = [_agent(method, s) for s in seeds]
    alone = [_agent(method, s) for s in seeds]
    joint = StackedMLPUpdate(together)
    singles = [StackedMLPUpdate([a]) for a in alone]
    for step in range(5):
        slots = _slots(step, len(seeds))
        got = joint.update(joint.gather(slots))
        for s, single in enumerate(singles):
            assert single.update(single.gather([slots[s]]))[0] == got[s]
    for a, b in zip(together, alone, strict=True):
        for x, y in zip(_state(a), _state(b), strict=True):
            assert torch.equal(x, y)


def test_grad_clipping_is_per_seed() -> None:
    """(c) One seed with a huge reward scale (its grad norm far above grad_clip), two with small ones: only the
    first is clipped, and each equals Agent.learn (which clips by its own norm)."""
    scales = [1000.0, 1e-3, 1e-3]
    reference = [_agent("dueling", s, reward_scale=r) for s, r in enumerate(scales)]
    agents = [_agent("dueling", s, reward_scale=r) for s, r in enumerate(scales)]
    update = StackedMLPUpdate(agents)
    clip = agents[0].config.grad_clip
    for step in range(3):
        slots = _slots(step, 3)
        expected = [agent.learn(slots=idx) for agent, idx in zip(reference, slots, strict=True)]
        got = update.update(update.gather(slots))
        assert got[0]["grad_norm"] > 10 * clip
        assert all(row["grad_norm"] < clip for row in got[1:])
        for mine, theirs in zip(got, expected, strict=True):
            assert mine["grad_norm"] == pytest.approx(theirs["grad_norm"], rel=1e-5)
    for ref, agent in zip(reference, agents, strict=True):
        _assert_same_state(ref, agent)


def test_clipped_step_is_the_clipped_gradient() -> None:
    """(c) The clipped seed's first Adam moment after one step is (1 − β1)·g·clip/‖g‖: its norm is
    (1 − β1)·grad_clip, the unclipped seeds' is (1 − β1)·‖g‖."""
    agents = [_agent("dqn", 0, reward_scale=1000.0), _agent("dqn", 1, reward_scale=1e-3)]
    update = StackedMLPUpdate(agents)
    stats = update.update(update.gather(_slots(0, 2)))
    beta1 = agents[0].optimizer.param_groups[0]["betas"][0]
    moments = [
        torch.linalg.vector_norm(torch.cat([a.optimizer.state[p]["exp_avg"].flatten() for p in a.model.parameters()]))
        for a in agents
    ]
    clip = agents[0].config.grad_clip
    assert stats[0]["grad_norm"] > 10 * clip
    assert float(moments[0]) == pytest.approx((1 - beta1) * clip, rel=1e-4)
    assert float(moments[1]) == pytest.approx((1 - beta1) * stats[1]["grad_norm"], rel=1e-4)


def test_agents_stay_current_for_learn_and_save(tmp_path) -> None:
    """The agents' torch state is a view of the stacked step's vectors: Agent.learn after stacked steps
    continues from them, and a saved and loaded agent equals the live one."""
    agents = [_agent("dueling", s) for s in (0, 1)]
    reference = [_agent("dueling", s) for s in (0, 1)]
    update = StackedMLPUpdate(agents)
    for step in range(3):
        slots = _slots(step, 2)
        update.update(update.gather(slots))
        for agent, idx in zip(reference, slots, strict=True):
            agent.learn(slots=idx)
    for agent, ref in zip(agents, reference, strict=True):
        agent.learn(slots=_slots(9, 1)[0])  # the torch path on the adopted memory
        ref.learn(slots=_slots(9, 1)[0])
        _assert_same_state(ref, agent)
    path = agents[1].save(tmp_path / "s1.pt")
    loaded = Agent.load(path)
    for x, y in zip(_state(loaded), _state(agents[1]), strict=True):
        assert torch.equal(x, y)
    size = (tmp_path / "s1.state.pt").stat().st_size  # the seed's own tensors only, not its neighbour's
    assert size < 4 * 4 * update.n_params


@pytest.mark.slow  # four short training runs (~10 s of CPU)
def test_train_seeds_fused_resumes_and_stays_near_torch(tmp_path, monkeypatch) -> None:
    """Through ``train_seeds`` (update="fused", the MLP default under auto): a stopped and resumed batch
    equals the uninterrupted one bit for bit (the stacked step adopts the loaded agents' state), and the
    weights stay within rounding-grown distance of the torch path's. (A seed's independence of its
    neighbours is ``test_seed_does_not_depend_on_its_neighbours``.)"""
    from agrl_ros.batched import resolve_update, train_seeds
    from agrl_ros.checkpoint import load_checkpoint

    assert resolve_update("auto", "dueling") == "fused"
    monkeypatch.setenv("AGRL_ENV_PROCESS", "0")  # all envs in this process: the update is what is tested
    small = {"buffer_size": 2_000, "batch_size": 16, "learning_starts": 16}
    common = dict(env_config={"road_engine": "fast"}, max_steps=90, progress=False, tensorboard=False, **small)

    def run(tag: str, seeds: list[int], update: str, episodes: int = 4, **kwargs) -> list:
        outs = [tmp_path / tag / f"s{s}" for s in seeds]
        train_seeds("lane-change", "dueling", seeds, outs, episodes=episodes, update=update, **common, **kwargs)
        results = []
        for out in outs:
            rows = (out / "episodes.csv").read_text().splitlines()
            header = rows[0].split(",")
            keep = [i for i, name in enumerate(header) if name != "wall_s"]
            table = [[row.split(",")[i] for i in keep] for row in rows]
            results.append((table, load_checkpoint(out / "last.pt").model.state_dict()))
        return results

    def same(a, b) -> None:
        assert a[0] == b[0]
        assert all(torch.equal(a[1][k], b[1][k]) for k in a[1])

    seeds = [0, 1]
    batched = run("batch", seeds, "fused")
    run("parts", seeds, "fused", episodes=2, checkpoint_every=1)
    for result, resumed in zip(batched, run("parts", seeds, "fused", resume=True), strict=True):
        same(resumed, result)
    for (rows_f, w_f), (_, w_t) in zip(batched, run("torch", seeds, "torch"), strict=True):
        assert int(rows_f[-1][rows_f[0].index("updates")]) > 20
        for key in w_t:
            torch.testing.assert_close(w_f[key], w_t[key], rtol=1e-2, atol=1e-3)
