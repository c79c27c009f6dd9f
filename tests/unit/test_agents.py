"""Agents: TD targets on a hand-made batch, method wiring, learning steps, exploration, save/load."""

import numpy as np
import pytest
import torch
from torch import nn

from agrl_ros.agents import Agent, build_agent, soft_update, td_target
from agrl_ros.checkpoint import load_checkpoint
from agrl_ros.hyperparams import METHODS
from agrl_ros.models import PAEKAN, MLPQNetwork, count_parameters
from agrl_ros.replay import Batch

SLOTS = ("ego", "leader", "left_leader", "left_follower", "right_leader", "right_follower")
FEATURES = tuple(f"{s}.{f}" for s in SLOTS for f in ("presence", "x", "y", "vx", "vy", "ax"))
ACTIONS = ("lane_left", "lane_keep", "lane_right")
SMALL = {"buffer_size": 1_000, "batch_size": 8, "learning_starts": 8}


class Table(nn.Module):
    """Q(s) read from a table by the state's first feature (an index)."""

    def __init__(self, q):
        super().__init__()
        self.q = torch.tensor(q, dtype=torch.float32)

    def forward(self, s):
        return self.q[s[:, 0].long()]


def _batch():
    # two transitions: s' = state 0 (not terminal), state 1 (terminal)
    next_obs = torch.tensor([[0.0], [1.0]])
    return Batch(
        torch.zeros(2, 1),
        torch.tensor([0, 1]),
        torch.tensor([1.0, -1.0]),
        next_obs,
        torch.tensor([0.0, 1.0]),
        np.arange(2),
    )


def test_dqn_target_uses_the_target_networks_max():
    online, target = Table([[9.0, 0.0, 1.0], [0, 0, 0]]), Table([[2.0, 3.0, 7.0], [5, 5, 5]])
    y = td_target(online, target, _batch(), gamma=0.8, double=False)
    assert torch.allclose(y, torch.tensor([1.0 + 0.8 * 7.0, -1.0]))


def test_double_dqn_target_evaluates_the_online_argmax_with_the_target_network():
    online, target = Table([[9.0, 0.0, 1.0], [0, 0, 0]]), Table([[2.0, 3.0, 7.0], [5, 5, 5]])
    y = td_target(online, target, _batch(), gamma=0.8, double=True)
    assert torch.allclose(y, torch.tensor([1.0 + 0.8 * 2.0, -1.0]))  # online argmax is action 0


def test_dueling_target_by_hand():
    # No trunk: V = w_v·s + b_v, A = W_a s + b_a, Q = V + A − mean(A) (eq. 2), then the DQN target (eq. 4).
    net = MLPQNetwork(2, 3, hidden=(), dueling=True)
    with torch.no_grad():
        net.value.weight.copy_(torch.tensor([[1.0, 2.0]]))
        net.value.bias.fill_(0.5)
        net.head.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]))
        net.head.bias.copy_(torch.tensor([0.0, 1.0, 2.0]))
    s2 = torch.tensor([[1.0, 2.0], [0.5, -1.0]])
    v = s2 @ torch.tensor([1.0, 2.0]) + 0.5
    a = s2 @ torch.tensor([[1.0, 0.0, -1.0], [0.0, 1.0, -1.0]]) + torch.tensor([0.0, 1.0, 2.0])
    q = v[:, None] + a - a.mean(-1, keepdim=True)
    assert torch.allclose(net(s2), q)
    batch = Batch(
        torch.zeros(2, 2),
        torch.tensor([0, 2]),
        torch.tensor([0.3, 0.2]),
        s2,
        torch.tensor([0.0, 0.0]),
        np.arange(2),
    )
    y = td_target(net, net, batch, gamma=0.8, double=False)
    assert torch.allclose(y, torch.tensor([0.3, 0.2]) + 0.8 * q.max(-1).values)


def test_methods_are_wired_as_the_paper_describes():
    prior = torch.rand(36)
    agents = {
        m: build_agent(m, FEATURES, ACTIONS, "lane-change", 0, prior=prior if METHODS[m].prior else None, **SMALL)
        for m in METHODS
    }
    assert count_parameters(agents["dueling"].model) == 76_292
    for method, table5 in (("rnd", 184_452), ("icm", 251_911), ("simhash", 76_292)):  # Table 5's counts
        agent = agents[method]
        intrinsic = [p for p in agent.intrinsic.parameters() if p.requires_grad] if agent.intrinsic else []
        assert count_parameters(agent.model) + sum(p.numel() for p in intrinsic) == table5, method
    assert not agents["dqn"].model.dueling and not agents["ddqn"].model.dueling and agents["ddqn"].spec.double
    assert count_parameters(agents["kan-idrl"].model) == 2_400 and agents["kan-idrl"].policy.metric == "random"
    assert count_parameters(agents["agrl"].model) == 2_436 and agents["agrl"].policy.metric == "euclidean"
    assert agents["agrl-wo-pa"].model.gate is None and agents["agrl-wo-pa"].policy.metric == "euclidean"
    assert torch.allclose(agents["agrl-uniform-pa"].model.gate.gate(), torch.ones(36))
    assert not torch.allclose(agents["agrl"].model.gate.gate(), torch.ones(36))
    assert agents["agrl-wo-ase"].policy.metric == "random" and agents["agrl-wo-ase"].model.gate is not None
    for m, metric in (("agrl-cosdir", "cosine"), ("agrl-signflip", "signflip"), ("agrl-topk", "topk")):
        assert agents[m].policy.metric == metric
    for m in ("rnd", "icm", "simhash"):
        assert agents[m].intrinsic.name == m and agents[m].model.dueling
    with pytest.raises(ValueError, match="prior"):
        build_agent("agrl", FEATURES, ACTIONS, "lane-change", 0)


def test_table2_settings_per_scenario():
    assert build_agent("dqn", FEATURES, ACTIONS, "lane-change").config.gamma == 0.8
    merging = build_agent("dqn", FEATURES, ACTIONS + ("accelerate", "decelerate"), "merging")
    assert (
        merging.config.gamma,
        merging.config.eps_decay,
        merging.config.buffer_size,
        merging.config.batch_size,
        merging.config.tau,
    ) == (0.95, 5e-5, 1_000_000, 256, 0.005)


def _random_transitions(agent, n, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s, s2 = rng.uniform(-1, 1, 36).astype(np.float32), rng.uniform(-1, 1, 36).astype(np.float32)
        agent.observe(s, int(rng.integers(3)), float(rng.normal()), s2, bool(rng.random() < 0.1), False)


@pytest.mark.parametrize("method", ["dqn", "ddqn", "dueling", "kan-idrl", "agrl", "rnd", "icm", "simhash"])
def test_learn_step_updates_online_and_soft_updates_target(method):
    agent = build_agent(
        method, FEATURES, ACTIONS, "lane-change", 0, prior=torch.rand(36) if method == "agrl" else None, **SMALL
    )
    _random_transitions(agent, 7)
    assert agent.learn() is None  # fewer than a batch
    _random_transitions(agent, 5)
    before_online = [p.detach().clone() for p in agent.model.parameters()]
    before_target = [p.detach().clone() for p in agent.target.parameters()]
    stats = agent.learn()
    assert stats is not None and np.isfinite(stats["loss"])
    assert any(not torch.equal(a, p) for a, p in zip(before_online, agent.model.parameters(), strict=True))
    tau = agent.config.tau
    for t0, o, t in zip(before_target, agent.model.parameters(), agent.target.parameters(), strict=True):
        assert torch.allclose(t, (1 - tau) * t0 + tau * o.detach(), atol=1e-6)
    if method in ("rnd", "icm", "simhash"):
        assert stats["intrinsic"] > 0


@pytest.mark.parametrize("method", ["rnd", "icm"])
def test_one_forward_pass_gives_the_bonus_and_the_loss_their_own_passes_give(method):
    # Agent.learn takes both from one pass (bonus_and_loss); written here as separate passes, the definitions
    agent = build_agent(method, FEATURES, ACTIONS, "lane-change", 0, **SMALL)
    _random_transitions(agent, 40)
    module, batch = agent.intrinsic, agent.replay.gather(agent.replay.draw(8))
    params = [p for p in module.parameters() if p.requires_grad]
    rng = module.generator.get_state() if method == "rnd" else None
    bonus, loss = module.bonus_and_loss(batch)
    if method == "rnd":
        module.generator.set_state(rng)
        per_sample = (module.predictor(batch.next_obs) - module.target(batch.next_obs)).pow(2).mean(-1)
        mask = (torch.rand(per_sample.shape, generator=module.generator) < module.update_proportion).float()
        explicit = (per_sample * mask).sum() / mask.sum().clamp(min=1.0)
    else:
        phi, phi_next = module.encoder(batch.obs), module.encoder(batch.next_obs)
        onehot = nn.functional.one_hot(batch.action, module.n_actions).float()
        forward_error = 0.5 * (module.forward_model(torch.cat([phi, onehot], -1)) - phi_next.detach()).pow(2).sum(-1)
        logits = module.inverse(torch.cat([phi, phi_next], -1))
        inverse = nn.functional.cross_entropy(logits, batch.action)
        explicit = (1 - module.forward_weight) * inverse + module.forward_weight * forward_error.mean()
    assert not bonus.requires_grad and torch.equal(bonus, module.bonus(batch)) and bool((bonus > 0).all())
    assert torch.equal(loss, explicit)
    grads = torch.autograd.grad(loss, params, retain_graph=True)
    for a, b in zip(grads, torch.autograd.grad(explicit, params), strict=True):
        assert torch.equal(a, b)


def test_soft_update_is_polyak():
    a, b = nn.Linear(2, 2), nn.Linear(2, 2)
    expected = 0.9 * b.weight.detach() + 0.1 * a.weight.detach()
    soft_update(b, a, 0.1)
    assert torch.allclose(b.weight, expected)


def test_each_exploration_method_changes_the_actions_taken():
    """Same network, same states, ε = 1: the exploratory actions (so the data collected) depend on the metric."""
    states = np.random.default_rng(1).uniform(-1, 1, (60, 36)).astype(np.float32)
    states[:, ::6] = states[:, ::6] > 0  # presence flags are binary
    chosen = {}
    for method in ("kan-idrl", "agrl-wo-pa", "agrl-cosdir", "agrl-signflip", "agrl-topk"):
        prior = torch.rand(36, generator=torch.Generator().manual_seed(0)) if METHODS[method].prior else None
        agent = build_agent(
            method, FEATURES, ACTIONS, "lane-change", 0, prior=prior, eps_start=1.0, eps_end=1.0, **SMALL
        )
        torch.manual_seed(0)
        with torch.no_grad():  # a non-trivial network, the same for every method
            net = PAEKAN(36, 3, gate=False)
            for p in net.parameters():
                p.normal_(0, 0.5)
            agent.model.shared.load_state_dict(net.shared.state_dict())
            agent.model.heads.load_state_dict(net.heads.state_dict())
        decisions = [agent.act(s) for s in states]
        assert all(d.explored for d in decisions)
        chosen[method] = tuple(d.action for d in decisions)
        if method != "kan-idrl":  # the attribution metrics pick argmax D_a
            assert all(np.isclose(d.sensitivity[d.action], d.sensitivity.max()) for d in decisions)
    assert len(set(chosen.values())) == len(chosen), chosen


def test_greedy_act_and_epsilon_decay():
    agent = build_agent("dueling", FEATURES, ACTIONS, "lane-change", 0, **SMALL)
    s = np.zeros(36, np.float32)
    d = agent.act(s, explore=False)
    assert not d.explored and d.epsilon == 0.0 and d.action == int(np.argmax(d.q))
    e0 = agent.epsilon
    _random_transitions(agent, 100)
    assert agent.epsilon < e0 and agent.step_count == 100


def test_save_and_load_resume_the_whole_agent(tmp_path):
    agent = build_agent("simhash", FEATURES, ACTIONS, "lane-change", 3, **SMALL)
    _random_transitions(agent, 30)
    for _ in range(3):
        agent.learn()
    path = agent.save(tmp_path / "a.pt")
    ckpt = load_checkpoint(path)  # what the decision node reads
    assert ckpt.method == "simhash" and ckpt.extra["step_count"] == 30
    back = Agent.load(path)
    assert (back.step_count, back.update_count, len(back.replay)) == (30, 3, 30)
    assert back.intrinsic.counts == agent.intrinsic.counts
    s = np.random.default_rng(5).uniform(-1, 1, 36).astype(np.float32)
    assert [agent.act(s).action for _ in range(20)] == [back.act(s).action for _ in range(20)]
    torch.manual_seed(0)
    a_stats = agent.learn()
    torch.manual_seed(0)
    assert back.learn() == a_stats


def test_one_epsilon_greedy_decision_for_training_and_the_node():
    """Agent.act is AttributionGuidedPolicy.decide (what the decision node calls): one coin, in one place."""
    from agrl_ros.exploration import AttributionGuidedPolicy

    agent = build_agent("agrl-wo-pa", FEATURES, ACTIONS, "lane-change", 4, eps_start=0.5, eps_end=0.5, **SMALL)
    node_policy = AttributionGuidedPolicy(agent.model, FEATURES, "euclidean", 4)  # the node's, same seed
    states = np.random.default_rng(1).uniform(-1, 1, (40, 36)).astype(np.float32)
    trained = [agent.act(s) for s in states]
    served = [node_policy.decide(s, 0.5) for s in states]
    assert [(d.action, d.explored) for d in trained] == [(d.action, d.explored) for d in served]
    assert 5 < sum(d.explored for d in trained) < 35 and all(d.epsilon == 0.5 for d in trained)
    # training skips LRP where it decides nothing: a greedy step is one forward pass
    assert all((d.relevance is None) != d.explored for d in trained)


def test_sensitivity_settings_and_the_sample_pick_reach_the_agent_and_survive_a_reload(tmp_path):
    """TrainConfig.gate_scale is λ of the gate (g = λ·σ(z), eq. 6), perturbation the policy's s̃, and
    agrl-dsample's pick the sample rule; the defaults are what AGRL has always run."""
    prior = torch.rand(36, generator=torch.Generator().manual_seed(0))
    default = build_agent("agrl", FEATURES, ACTIONS, "lane-change", 0, prior=prior, **SMALL)
    assert (default.policy.pick, default.policy.perturbation, default.model.gate.scale) == ("argmax", "additive", 2.0)
    varied = build_agent(
        "agrl", FEATURES, ACTIONS, "lane-change", 0, prior=prior, gate_scale=4.0, perturbation="multiplicative", **SMALL
    )
    assert varied.model.gate.scale == 4.0 and varied.policy.perturbation == "multiplicative"
    torch.testing.assert_close(varied.model.gate.gate(), 2.0 * default.model.gate.gate())  # same logits, λ 4 vs 2
    sampling = build_agent("agrl-dsample", FEATURES, ACTIONS, "lane-change", 0, prior=prior, **SMALL)
    assert sampling.policy.pick == "sample" and sampling.policy.metric == "euclidean"
    assert METHODS["agrl-dsample"].gate and METHODS["agrl-dsample"].prior
    back = Agent.load(varied.save(tmp_path / "v.pt"))
    assert back.model.gate.scale == 4.0 and back.policy.perturbation == "multiplicative"
    assert Agent.load(sampling.save(tmp_path / "s.pt")).policy.pick == "sample"
    for bad in ({"perturbation": "relative"}, {"gate_scale": 0.0}):
        with pytest.raises(ValueError, match="perturbation|gate_scale"):
            build_agent("agrl", FEATURES, ACTIONS, "lane-change", 0, prior=prior, **bad)


def test_bonus_weight_scales_each_intrinsic_bonus_and_survives_a_reload(tmp_path):
    """TrainConfig.bonus_weight is RND's β, ICM's η and SimHash's β; unset, each keeps its reference value, and
    a method without a bonus refuses it rather than ignoring it."""
    states = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (9, 36)).astype(np.float32))
    batch = Batch(states[:8], torch.arange(8) % 3, torch.zeros(8), states[1:], torch.zeros(8), np.arange(8))
    for method, reference in (("rnd", 0.5), ("icm", 0.01), ("simhash", 0.01)):
        default = build_agent(method, FEATURES, ACTIONS, "lane-change", 3, **SMALL)
        weighted = build_agent(method, FEATURES, ACTIONS, "lane-change", 3, bonus_weight=reference / 10, **SMALL)
        coefficient = "eta" if method == "icm" else "beta"
        assert getattr(default.intrinsic, coefficient) == reference
        assert getattr(weighted.intrinsic, coefficient) == reference / 10
        # same seed, same networks (SimHash: same projection, no counts yet): the bonus is linear in its weight
        torch.testing.assert_close(weighted.intrinsic.bonus(batch), default.intrinsic.bonus(batch) / 10)
        back = Agent.load(weighted.save(tmp_path / f"{method}.pt"))
        assert getattr(back.intrinsic, coefficient) == reference / 10
    with pytest.raises(ValueError, match="no intrinsic bonus"):
        build_agent("dueling", FEATURES, ACTIONS, "lane-change", 0, bonus_weight=0.1)
    with pytest.raises(ValueError, match="bonus_weight must be positive"):
        build_agent("icm", FEATURES, ACTIONS, "lane-change", 0, bonus_weight=0.0)


def test_shielded_exploration_takes_argmax_d_among_the_maneuvers_the_supervisor_allows():
    from agrl_ros.supervisor import Supervisor

    prior = torch.rand(36, generator=torch.Generator().manual_seed(0))
    common = dict(prior=prior, eps_start=1.0, eps_end=1.0, **SMALL)
    shielded = build_agent("agrl-shielded", FEATURES, ACTIONS, "lane-change", 0, **common)
    plain = build_agent("agrl", FEATURES, ACTIONS, "lane-change", 0, **common)
    assert plain.shield is None and shielded.shield is not None
    supervisor = Supervisor("lane-change", "enforce")
    states = np.random.default_rng(2).uniform(-1, 1, (80, 36)).astype(np.float32)
    states[:, ::6] = states[:, ::6] > 0
    restricted = 0
    for s in states:
        a, b = plain.act(s), shielded.act(s)
        allowed = supervisor.allowed(s)
        np.testing.assert_array_equal(a.attribution_change, b.attribution_change)  # same net, same draws
        if allowed.any():
            assert allowed[b.action] and b.attribution_change[b.action] == b.attribution_change[allowed].max()
        else:
            assert b.action == a.action, "none allowed: AGRL's own pick"
        restricted += not allowed[a.action] and allowed.any()
    assert restricted > 5, "states where AGRL's pick was not allowed and the shield chose another"
