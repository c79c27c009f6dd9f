"""Attribution-sensitivity exploration (Algorithm 1, eq. 19–24, Table 1)."""

import math

import numpy as np
import pytest
import torch

from agrl_ros.attribution import lrp
from agrl_ros.exploration import (
    PERTURBATION_SIGMA,
    SAMPLE_UNIFORM_SHARE,
    AttributionGuidedPolicy,
    EpsilonSchedule,
    argmax_among,
    argmax_random_ties,
    attribution_change,
    perturb,
    perturbation_scales,
    sample_by_sensitivity,
    sample_probabilities,
)
from agrl_ros.models import PAEKAN

FEATURES = ("presence", "x", "y", "vx", "vy", "ax")
SLOTS = ("ego", "leader", "left_leader", "left_follower", "right_leader", "right_follower")
NAMES = [f"{slot}.{feature}" for slot in SLOTS for feature in FEATURES]


def model_and_states(seed: int = 0) -> tuple[PAEKAN, np.ndarray]:
    torch.manual_seed(seed)
    model = PAEKAN(36, 3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    rng = np.random.default_rng(seed)
    states = rng.uniform(-1, 1, (64, 36)).astype(np.float32)
    states[:, ::6] = (states[:, ::6] > 0).astype(np.float32)
    return model, states


def test_perturbation_scales_follow_table_1():
    sigma = perturbation_scales(NAMES)
    assert sigma.shape == (36,)
    assert list(sigma[:6]) == pytest.approx([0.0, 0.03, 0.03, 0.02, 0.02, 0.01])
    assert np.array_equal(sigma[6:12], sigma[:6])
    with pytest.raises(ValueError, match="no perturbation scale"):
        perturbation_scales(["ego.heading"])


def test_perturbation_keeps_presence_stays_in_range_and_has_table_1_spread():
    sigma = perturbation_scales(NAMES)
    rng = np.random.default_rng(0)
    states = np.zeros((20000, 36), dtype=np.float32)
    states[:, ::6] = 1.0
    out = perturb(states, sigma, rng)
    assert np.array_equal(out[:, ::6], states[:, ::6]), "presence is binary and is kept"
    measured = out.std(0)
    for i, name in enumerate(NAMES):
        expected = PERTURBATION_SIGMA[name.split(".")[1]]
        if expected:
            assert measured[i] == pytest.approx(expected, rel=0.05)
    edge = np.full((1000, 36), 0.995, dtype=np.float32)
    clipped = perturb(edge, sigma, rng)
    assert clipped.max() <= 1.0 and clipped.min() >= -1.0 and (clipped == 1.0).any()


def test_attribution_change_metrics_on_constructed_vectors():
    r = np.array([[[1.0, 2.0, -3.0, 0.5, 0.1, 0.2], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]]])
    r_tilde = np.array([[[1.0, 2.0, 3.0, 0.5, 0.1, 0.2], [-2.0, 0.0, 0.0, 0.0, 0.0, 0.0]]])
    np.testing.assert_allclose(attribution_change(r, r_tilde, "euclidean"), [[6.0, 3.0]])
    cosine = attribution_change(r, r_tilde, "cosine")
    assert float(cosine[0, 1]) == pytest.approx(2.0)  # opposite directions
    assert float(cosine[0, 0]) == pytest.approx(1 - (1 + 4 - 9 + 0.25 + 0.01 + 0.04) / (1 + 4 + 9 + 0.25 + 0.01 + 0.04))
    np.testing.assert_allclose(attribution_change(r, r_tilde, "signflip"), [[1 / 6, 1 / 6]])
    # top-2 by |r|: {2, 1} and {2, 1} → nothing leaves; second action: {0, ·} ties resolved by topk either way
    assert float(attribution_change(r, r_tilde, "topk", k=2)[0, 0]) == 0.0
    moved = np.array([[[0.0, 0.0, 0.0, 5.0, 4.0, 0.0]]])
    assert float(attribution_change(r[:, :1], moved, "topk", k=2)[0, 0]) == 1.0
    with pytest.raises(ValueError):
        attribution_change(r, r_tilde, "manhattan")


def test_epsilon_schedule_is_exponential_decay():
    schedule = EpsilonSchedule(1.0, 0.05, 5e-4)
    assert schedule(0) == pytest.approx(1.0)
    assert schedule(2000) == pytest.approx(0.05 + 0.95 * math.exp(-1.0))
    values = [schedule(t) for t in range(0, 50000, 1000)]
    assert all(a > b for a, b in zip(values, values[1:], strict=False))
    assert values[-1] == pytest.approx(0.05, abs=1e-6)


def test_greedy_and_exploratory_choices():
    model, states = model_and_states()
    policy = AttributionGuidedPolicy(model, NAMES, seed=1)
    for s in states[:16]:
        greedy = policy.decide(s, epsilon=0.0)
        assert not greedy.explored and greedy.action == int(greedy.q.argmax())
        explored = policy.decide(s, epsilon=1.0)
        assert explored.explored and explored.action == int(explored.attribution_change.argmax())
        assert explored.relevance.shape == (3, 36) and explored.attribution_change.shape == (3,)
        assert explored.sensitivity is explored.attribution_change, "the old name still reads D_a"


def test_batched_attribution_change_equals_a_loop_over_actions():
    model, states = model_and_states(2)
    policy = AttributionGuidedPolicy(model, NAMES, seed=5)
    q, r, r_tilde, d, residual = policy.attributions(states[:8])
    np.testing.assert_allclose(r.astype(np.float64).sum(-1) + residual, q, rtol=1e-6, atol=1e-6)
    replay = np.random.default_rng(5)  # the same noise the policy drew
    perturbed = perturb(states[:8], policy.sigma, replay)
    clear = model.trace(torch.from_numpy(states[:8])).hidden.abs().min(-1).values > 1e-2
    for b in np.flatnonzero(clear.numpy()):  # near-zero denominators amplify float32 rounding
        for a in range(3):
            ra = lrp(model, torch.from_numpy(states[b : b + 1]))[0, a]
            rta = lrp(model, torch.from_numpy(perturbed[b : b + 1]))[0, a]
            assert d[b, a] == pytest.approx(float((ra - rta).norm()), rel=1e-3, abs=1e-4)
            np.testing.assert_allclose(r[b, a], ra.numpy(), rtol=1e-4, atol=1e-4)


def test_one_decision_is_one_forward_pass(monkeypatch):
    model, states = model_and_states()
    calls = []
    policy = AttributionGuidedPolicy(model, NAMES)
    engine = policy.engine
    monkeypatch.setattr(policy, "engine", lambda s: calls.append(s.shape) or engine(s))
    policy.decide(states[0], epsilon=1.0)
    assert calls == [(2, 36)], "s and s̃ in one batch, all actions at once"


def test_decisions_are_reproducible_for_a_seed():
    model, states = model_and_states()
    runs = []
    for _ in range(2):
        policy = AttributionGuidedPolicy(model, NAMES, metric="euclidean", seed=42)
        runs.append([policy.decide(s, epsilon=0.5).action for s in states])
    assert runs[0] == runs[1]
    other = AttributionGuidedPolicy(model, NAMES, seed=43)
    assert [other.decide(s, epsilon=0.5).action for s in states] != runs[0]


def test_early_action_is_the_decision_and_changes_no_random_draw():
    model, states = model_and_states()
    plain = AttributionGuidedPolicy(model, NAMES, seed=7)
    early = AttributionGuidedPolicy(model, NAMES, seed=7)
    explored = 0
    for s in states:
        handed: list[tuple[int, bool]] = []
        a = plain.decide(s, epsilon=0.3)
        b = early.decide(s, epsilon=0.3, on_action=lambda action, explore, h=handed: h.append((action, explore)))
        assert handed == [(b.action, b.explored)], "called once, with the decision's action"
        assert (a.action, a.explored) == (b.action, b.explored)
        np.testing.assert_array_equal(a.relevance, b.relevance)
        np.testing.assert_array_equal(a.attribution_change, b.attribution_change)
        np.testing.assert_allclose(a.q, b.q, rtol=1e-6, atol=1e-7)
        total = b.relevance.astype(np.float64).sum(-1) + b.residual  # true to the early Q it keeps
        np.testing.assert_allclose(total, b.q, rtol=1e-6, atol=1e-6)
        explored += b.explored
    assert 5 < explored < 40, "both kinds of step were exercised"


def test_greedy_action_is_handed_over_before_the_attribution_pass(monkeypatch):
    model, states = model_and_states()
    policy = AttributionGuidedPolicy(model, NAMES)
    events: list[str] = []
    attributions = policy.attributions
    monkeypatch.setattr(policy, "attributions", lambda s: events.append("lrp") or attributions(s))
    policy.decide(states[0], epsilon=0.0, on_action=lambda *_: events.append("action"))
    assert events == ["action", "lrp"]
    events.clear()
    policy.decide(states[0], epsilon=1.0, on_action=lambda *_: events.append("action"))
    assert events == ["lrp", "action"], "an exploratory action needs D_a first"


@pytest.mark.parametrize("metric", ["cosine", "signflip", "topk"])
def test_ablation_metrics_drive_exploration(metric):
    model, states = model_and_states(3)
    policy = AttributionGuidedPolicy(model, NAMES, metric=metric, seed=0)
    for s in states[:8]:
        decision = policy.decide(s, epsilon=1.0)
        assert decision.attribution_change[decision.action] == pytest.approx(decision.attribution_change.max())


def test_random_metric_is_uniform_epsilon_greedy():
    model, states = model_and_states()
    policy = AttributionGuidedPolicy(model, NAMES, metric="random", seed=0)
    actions = [policy.decide(states[0], epsilon=1.0, attribution=False).action for _ in range(3000)]
    counts = np.bincount(actions, minlength=3) / 3000
    assert np.all(np.abs(counts - 1 / 3) < 0.04)


def test_ties_are_broken_uniformly():
    rng = np.random.default_rng(0)
    picks = [argmax_random_ties(np.array([0.5, 0.5, 0.1]), rng) for _ in range(400)]
    assert set(picks) == {0, 1} and 150 < picks.count(0) < 250
    assert argmax_random_ties(np.array([0.1, 0.9, 0.5]), rng) == 1


def test_feature_count_must_match_model():
    model, _ = model_and_states()
    with pytest.raises(ValueError, match="feature names"):
        AttributionGuidedPolicy(model, NAMES[:30])


def test_reference_rule_changes_the_explanation_not_the_exploration():
    model, states = model_and_states(4)
    paper = AttributionGuidedPolicy(model, NAMES, seed=3)
    by_reference = AttributionGuidedPolicy(model, NAMES, seed=3, attribution="lrp-ref")
    x0 = by_reference.reference
    assert x0[NAMES.index("ego.presence")] == 1.0 and np.count_nonzero(x0) == 1
    q0 = model(torch.from_numpy(x0)[None]).detach().numpy()[0]
    for s in states[:24]:
        a, b = paper.decide(s, epsilon=0.5), by_reference.decide(s, epsilon=0.5)
        assert (a.action, a.explored) == (b.action, b.explored)
        np.testing.assert_array_equal(a.attribution_change, b.attribution_change)
        np.testing.assert_array_equal(a.relevance_perturbed, b.relevance_perturbed)
        # relevance sums to Q(s) − Q(x₀): the reference's Q is in the residual
        np.testing.assert_allclose(b.relevance.astype(np.float64).sum(-1) + b.residual, b.q, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(b.residual, q0, atol=1e-3)
        absent = s == x0
        assert np.all(b.relevance[:, absent] == 0.0)
    assert paper.rng.bit_generator.state == by_reference.rng.bit_generator.state
    with pytest.raises(ValueError, match="attribution rule"):
        AttributionGuidedPolicy(model, NAMES, attribution="lrp-eps")


def test_multiplicative_perturbation_scales_by_the_state_and_draws_what_the_additive_one_draws():
    sigma = perturbation_scales(NAMES)
    states = np.random.default_rng(0).uniform(-1, 1, (20000, 36)).astype(np.float32)
    states[:, ::6] = 1.0
    states[:, 1] = 0.0  # a zero feature: Algorithm 1's N(0, σ² s²) leaves it alone
    additive_rng, multiplicative_rng = np.random.default_rng(4), np.random.default_rng(4)
    perturb(states, sigma, additive_rng)
    multiplicative = perturb(states, sigma, multiplicative_rng, form="multiplicative")
    assert additive_rng.bit_generator.state == multiplicative_rng.bit_generator.state, "the same draws"
    assert np.array_equal(multiplicative[:, ::6], states[:, ::6]) and np.all(multiplicative[:, 1] == 0.0)
    noise = np.random.default_rng(4).standard_normal(states.shape, dtype=np.float32)
    np.testing.assert_array_equal(multiplicative, np.clip(states + noise * states * sigma, -1, 1))
    spread = (multiplicative - states).std(0)
    expected = sigma * np.sqrt(np.mean(np.square(states), 0))  # the std of σ_i·s_i·N(0, 1) over the states
    np.testing.assert_allclose(spread[2:6], expected[2:6], rtol=0.05)
    with pytest.raises(ValueError, match="perturbation"):
        perturb(states, sigma, additive_rng, form="relative")


def test_perturbation_form_changes_d_a_not_the_random_stream():
    model, states = model_and_states(5)
    additive = AttributionGuidedPolicy(model, NAMES, seed=2)
    multiplicative = AttributionGuidedPolicy(model, NAMES, seed=2, perturbation="multiplicative")
    for s in states[:24]:
        a, b = additive.decide(s, epsilon=0.5), multiplicative.decide(s, epsilon=0.5)
        assert a.explored == b.explored
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.relevance, b.relevance)
        assert not np.array_equal(a.attribution_change, b.attribution_change)
        if not a.explored:
            assert a.action == b.action
    assert additive.rng.bit_generator.state == multiplicative.rng.bit_generator.state
    with pytest.raises(ValueError, match="perturbation"):
        AttributionGuidedPolicy(model, NAMES, perturbation="relative")


def test_sample_pick_probabilities_on_constructed_values():
    beta = SAMPLE_UNIFORM_SHARE
    assert beta == 0.5, "the rule's one parameter, fixed before its runs (docs/exploration.md)"
    np.testing.assert_allclose(
        sample_probabilities(np.array([2.0, 0.0, 0.0])), [1 - beta + beta / 3, beta / 3, beta / 3]
    )
    np.testing.assert_allclose(sample_probabilities(np.array([3.0, 1.0, 0.0, 0.0, 0.0])), [0.475, 0.225, 0.1, 0.1, 0.1])
    np.testing.assert_allclose(sample_probabilities(np.zeros(3)), [1 / 3] * 3)
    np.testing.assert_allclose(sample_probabilities(np.array([1e-30, 1e-30, 1e-30])), [1 / 3] * 3)
    d = np.random.default_rng(0).exponential(size=(200, 5))
    p = np.stack([sample_probabilities(row) for row in d])
    np.testing.assert_allclose(p.sum(1), 1.0)
    assert p.min() >= beta / 5 - 1e-12 and p.max() <= 1 - beta + beta / 5 + 1e-12
    assert np.array_equal(np.argsort(p, 1, kind="stable"), np.argsort(d, 1, kind="stable")), "D's order is kept"


def test_sample_pick_is_the_inverse_cdf_draw_of_generator_choice():
    """The explicit slow version: numpy's own weighted choice, from the same generator state, picks the same."""
    values = np.random.default_rng(1).exponential(size=(500, 3)).astype(np.float32)
    fast, slow = np.random.default_rng(9), np.random.default_rng(9)
    for d in values:
        assert sample_by_sensitivity(d, fast) == int(slow.choice(3, p=sample_probabilities(d)))
    assert fast.bit_generator.state == slow.bit_generator.state, "one draw per pick"


def test_sample_pick_does_not_collapse_where_argmax_does():
    """A state on which argmax D_a takes one action nearly every time (the diagnosed failure): the sample pick
    spreads its picks with the probabilities of the rule, each action at least β/|A| of them."""
    model, states = model_and_states(6)
    argmax_policy = AttributionGuidedPolicy(model, NAMES, seed=0)
    sample_policy = AttributionGuidedPolicy(model, NAMES, seed=0, pick="sample")
    shares = []
    for s in states[:16]:
        picks = [argmax_policy.decide(s, epsilon=1.0).action for _ in range(60)]
        shares.append(np.bincount(picks, minlength=3).max() / 60)
    state = states[int(np.argmax(shares))]
    assert max(shares) >= 0.95, "a state where argmax D_a (nearly) always picks one action"
    n = 2000
    decisions = [sample_policy.decide(state, epsilon=1.0) for _ in range(n)]
    counts = np.bincount([d.action for d in decisions], minlength=3) / n
    expected = np.mean([sample_probabilities(d.attribution_change) for d in decisions], 0)
    np.testing.assert_allclose(counts, expected, atol=0.035)
    assert counts.min() > SAMPLE_UNIFORM_SHARE / 3 - 0.035 and counts.max() < 0.72
    entropy = -(counts * np.log2(counts)).sum()
    assert entropy > 1.2, f"{counts}: close to the 1.58 bits of uniform, far from argmax's ~0"


def test_argmax_among_the_allowed_actions():
    rng = np.random.default_rng(0)
    d = np.array([0.9, 0.5, 0.7], np.float32)
    assert argmax_among(d, np.array([False, True, True]), rng) == 2
    assert argmax_among(d, np.array([False, True, False]), rng) == 1
    assert argmax_among(d, np.zeros(3, bool), rng) == 0, "none allowed: every action is a candidate"
    assert argmax_among(d, np.ones(3, bool), rng) == 0


def test_candidates_limit_exploratory_picks_only_and_are_asked_on_exploratory_steps_only():
    model, states = model_and_states(7)
    plain, shielded = AttributionGuidedPolicy(model, NAMES, seed=4), AttributionGuidedPolicy(model, NAMES, seed=4)
    asked: list[np.ndarray] = []

    def keep_or_right(state: np.ndarray) -> np.ndarray:
        asked.append(state)
        return np.array([False, True, True])

    explored = moved = 0
    for s in states:
        a = plain.decide(s, epsilon=0.4, attribution=False)
        b = shielded.decide(s, epsilon=0.4, attribution=False, candidates=keep_or_right)
        assert a.explored == b.explored
        if b.explored:
            explored += 1
            np.testing.assert_array_equal(asked[-1], s)
            assert b.action == 1 + int(np.argmax(b.attribution_change[1:])), "the best allowed action"
            assert a.action == int(np.argmax(a.attribution_change))
            moved += a.action != b.action
        else:
            assert a.action == b.action == int(b.q.argmax())
    assert len(asked) == explored and 5 < explored < 60 and moved > 0
    assert plain.rng.bit_generator.state == shielded.rng.bit_generator.state, "the shield draws nothing"
