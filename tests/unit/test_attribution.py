"""LRP-KAN (eq. 12–15): conservation, the slow explicit reference, a network computed by hand, the gate."""

import math

import numpy as np
import pytest
import torch

from agrl_ros.attribution import (
    absorbed_reference,
    attribute,
    global_importance,
    global_importance_of_policy,
    lrp,
    lrp_from_trace,
    lrp_reference,
    reference_state,
    rule_reference,
    stabilise,
    vanishing_hidden_state,
)
from agrl_ros.models import PAEKAN


def trained_looking_model(n_features: int = 36, n_actions: int = 3, seed: int = 0) -> PAEKAN:
    """Random weights of a realistic scale and a non-uniform gate, so no part of the rule is trivial."""
    torch.manual_seed(seed)
    model = PAEKAN(n_features, n_actions)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


def random_states(n: int, n_features: int = 36) -> torch.Tensor:
    s = torch.rand(n, n_features) * 2 - 1
    s[:, ::6] = (s[:, ::6] > 0).float()  # presence features are 0/1
    return s


def test_relevances_have_batch_action_feature_shape():
    model = trained_looking_model(42, 5)
    assert lrp(model, random_states(7, 42)).shape == (7, 5, 42)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_conservation_relevances_sum_to_q_values(dtype):
    model = trained_looking_model().to(dtype)
    s = random_states(512).to(dtype)
    trace = model.trace(s)
    eps = 1e-6 if dtype == torch.float32 else 1e-12  # in float64 the stabiliser is the only gap left
    relevance = lrp_from_trace(trace, eps).detach()
    # Where no denominator is near zero; float32 sums of 36 edge outputs carry ~1e-6 absolute error.
    clear = trace.hidden.abs().min(-1).values > 1e-2
    assert clear.sum() > 300
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(relevance.sum(-1)[clear], trace.q.detach()[clear], atol=tol, rtol=tol)


def vanishing_states(model: PAEKAN, n: int) -> torch.Tensor:
    """States of ``model`` with one hidden activation moved (by one feature) to ~0: LRP's worst case."""
    found = []
    for s in random_states(4 * n, model.n_features):
        try:
            found.append(vanishing_hidden_state(model, s))
        except ValueError:
            continue
        if len(found) == n:
            return torch.stack(found)
    raise AssertionError("too few states with a hidden zero crossing")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_relevance_plus_residual_is_q_where_a_hidden_activation_vanishes(dtype):
    model = trained_looking_model().to(dtype)
    states = torch.cat([vanishing_states(model, 6), random_states(64)]).to(dtype)
    out = attribute(model, states)
    assert (model.trace(states[:6]).hidden.abs().min(-1).values < 1e-5).all()
    # the relevances alone miss Q by a clear share there (the old contract): the residual is not a rounding
    missed = (out.residual[:6].abs() / out.q[:6].abs()).amax(-1)
    assert (missed > 1e-2).all(), missed
    total = out.relevance.double().sum(-1) + out.residual.double()
    assert ((total - out.q.double()).abs() <= 1e-6 * (out.q.double().abs() + out.residual.double().abs())).all()


def test_residual_is_what_the_stabiliser_absorbed():
    model = trained_looking_model(12, 4, seed=2).double()
    states = torch.cat([vanishing_states(model, 3), random_states(3, 12).double()])
    out = attribute(model, states)
    trace = model.trace(states)
    hidden_relevance = trace.value_edges + trace.advantage_edges - trace.advantage_edges.mean(1, keepdim=True)
    shift = stabilise(trace.hidden)
    absorbed = (hidden_relevance * ((shift - trace.hidden) / shift).unsqueeze(1)).sum(-1)  # Σ_k R_k·ε·sign/(h+ε·sign)
    torch.testing.assert_close(out.residual, absorbed.detach(), rtol=1e-6, atol=1e-12)
    assert out.residual[:3].abs().max() > 1e-2 and out.residual[3:].abs().max() < 1e-4
    for state, q in zip(states, out.q, strict=True):  # the explicit loop's relevance and absorption make Q too
        explicit = lrp_reference(model, state).sum(-1) + absorbed_reference(model, state)
        torch.testing.assert_close(explicit, q, rtol=1e-6, atol=1e-6)


def test_fast_lrp_equals_slow_explicit_loop():
    model = trained_looking_model(12, 5, seed=3)
    s = random_states(4, 12)
    fast = lrp(model, s).double()
    for b in range(4):
        torch.testing.assert_close(fast[b], lrp_reference(model, s[b]), atol=2e-5, rtol=1e-4)


def test_tiny_network_by_hand():
    # Two inputs, one hidden node, two actions; splines off so that every edge is w·silu(x).
    model = PAEKAN(2, 2, gate=False, hidden=1)
    with torch.no_grad():
        for layer in (model.shared, model.heads):
            layer.spline_scale.zero_()
        model.shared.base_weight.copy_(torch.tensor([[1.0, 2.0]]))
        model.heads.base_weight.copy_(torch.tensor([[0.5], [1.0], [-1.0]]))  # V, A_0, A_1

    def silu(v: float) -> float:
        return v / (1 + math.exp(-v))

    x = [0.5, 0.3]
    phi = [1.0 * silu(x[0]), 2.0 * silu(x[1])]
    h = sum(phi)
    v, a0, a1 = 0.5 * silu(h), 1.0 * silu(h), -1.0 * silu(h)
    q = [v + a0 - (a0 + a1) / 2, v + a1 - (a0 + a1) / 2]
    expected = torch.tensor([[phi[0] / h * q[a], phi[1] / h * q[a]] for a in range(2)])

    relevance = lrp(model, torch.tensor([x]))[0]
    torch.testing.assert_close(relevance, expected, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(model(torch.tensor([x]))[0], torch.tensor(q), atol=1e-6, rtol=1e-5)


def test_dueling_relevance_is_the_same_combination_of_head_relevances():
    model = trained_looking_model(10, 4, seed=5)
    trace = model.trace(random_states(6, 10))
    # LRP-KAN on each head alone: a single layer hands node k exactly its edge output phi_k.
    share = trace.shared_edges / stabilise(trace.hidden).unsqueeze(-1)  # [B, H, F]
    r_value = torch.einsum("bh,bhf->bf", trace.value_edges[:, 0], share)
    r_adv = torch.einsum("bah,bhf->baf", trace.advantage_edges, share)
    combined = r_value.unsqueeze(1) + r_adv - r_adv.mean(1, keepdim=True)
    torch.testing.assert_close(lrp_from_trace(trace), combined, atol=1e-5, rtol=1e-5)


def test_relevance_passes_through_the_gate_to_the_raw_feature():
    gated = trained_looking_model(8, 3, seed=7)
    with torch.no_grad():
        gated.gate.logits.copy_(torch.linspace(-2, 2, 8))
    plain = PAEKAN(8, 3, gate=False)
    plain.load_state_dict({k: v for k, v in gated.state_dict().items() if not k.startswith("gate")})
    s = random_states(5, 8)
    torch.testing.assert_close(lrp(gated, s), lrp(plain, s * gated.gate.gate().detach()))


def test_stabilised_denominator_never_zero_and_keeps_sign():
    z = torch.tensor([0.0, -0.0, 1e-9, -1e-9, 2.0, -2.0])
    out = stabilise(z, 1e-6)
    assert torch.all(out != 0)
    assert out[0] > 0 and out[3] < 0 and out[5] == pytest.approx(-2.0 - 1e-6)


def test_global_importance_is_mean_absolute_greedy_relevance():
    model = trained_looking_model(seed=9)
    s = random_states(300)
    u = global_importance_of_policy(model, s, batch_size=64)
    trace = model.trace(s)
    greedy = trace.q.argmax(-1)
    r = lrp_from_trace(trace)[torch.arange(300), greedy].detach()
    torch.testing.assert_close(u, r.abs().mean(0), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(global_importance(torch.tensor([[1.0, -2.0], [-3.0, 0.0]])), torch.tensor([2.0, 1.0]))


def test_reference_state_is_the_empty_road_and_rules_are_checked():
    names = ["ego.presence", "ego.x", "leader.presence", "leader.vx"]
    assert reference_state(names).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert rule_reference("lrp", names) is None
    np.testing.assert_array_equal(rule_reference("lrp-ref", names), reference_state(names))
    with pytest.raises(ValueError, match="lrp, lrp-ref"):
        rule_reference("deeplift", names)


def test_reference_rule_sums_to_q_minus_the_reference_q():
    model = trained_looking_model().double()
    x0 = reference_state([f"{slot}.{f}" for slot in ("ego", *"abcde") for f in ("presence", *"xyuvw")])
    states = torch.cat([vanishing_states(model, 4), random_states(128).double()])
    out = attribute(model, states, reference=x0)
    q0 = model(torch.from_numpy(x0).double()[None]).detach()
    total = out.relevance.sum(-1) + out.residual
    torch.testing.assert_close(total, out.q, rtol=1e-12, atol=1e-12)
    # the residual is Q(x₀) and what ε absorbed, which stays small: ΔR_k / Δh_k is a bounded slope, not 1/h_k
    assert (out.residual - q0).abs().max() < 1e-4
    assert (out.relevance.sum(-1) - (out.q - q0)).abs().max() < 1e-4


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_feature_equal_to_its_reference_gets_no_relevance(dtype):
    model = trained_looking_model(12, 3, seed=4).to(dtype)
    x0 = torch.zeros(12, dtype=dtype)
    x0[0] = 1.0
    states = random_states(32, 12).to(dtype)
    at_reference = torch.rand(32, 12) < 0.4
    states[at_reference] = x0.expand(32, 12)[at_reference]
    at_reference = states == x0  # presence flags may equal it already
    relevance = lrp(model, states, reference=x0)
    assert relevance.abs().amax(1)[at_reference].max() <= 1e-6 * relevance.abs().max()
    assert (relevance.abs().amax(1)[~at_reference] > 0).all()


def test_reference_rule_equals_slow_explicit_loop_and_its_residual():
    model = trained_looking_model(12, 5, seed=3)
    x0 = torch.rand(12) * 2 - 1
    s = random_states(4, 12)
    out = attribute(model, s, reference=x0)
    for b in range(4):
        torch.testing.assert_close(
            out.relevance[b].double(), lrp_reference(model, s[b], reference=x0), atol=2e-5, rtol=1e-4
        )
        torch.testing.assert_close(
            out.residual[b].double(), absorbed_reference(model, s[b], reference=x0), atol=2e-5, rtol=1e-4
        )
    assert (out.residual.abs() > 1e-3).any(), "Q(x₀) is in the residual"
