"""PAE-KAN and KAN layer: parameter counts (Table 5), B-spline basis, gate initialisation (eq. 5–6, 16–17)."""

import math

import pytest
import torch

from agrl_ros.models import (
    PAEKAN,
    KANLayer,
    MLPQNetwork,
    build_model,
    count_parameters,
    gate_logits_from_importance,
)


def test_parameter_counts_match_table_5():
    assert count_parameters(PAEKAN(36, 3)) == 2436
    assert count_parameters(PAEKAN(36, 3, gate=False)) == 2400
    assert count_parameters(MLPQNetwork(36, 3, dueling=True)) == 76292
    layer = KANLayer(36, 6)
    assert count_parameters(layer) == 36 * 6 * 10  # 8 spline coefficients + base weight + spline scale per edge


def scalar_bspline(x: float, knots: list[float], c: int, order: int) -> float:
    if order == 0:
        return 1.0 if knots[c] <= x < knots[c + 1] else 0.0
    left = (x - knots[c]) / (knots[c + order] - knots[c]) * scalar_bspline(x, knots, c, order - 1)
    right_width = knots[c + order + 1] - knots[c + 1]
    right = (knots[c + order + 1] - x) / right_width * scalar_bspline(x, knots, c + 1, order - 1)
    return left + right


def test_fast_basis_equals_recursion_and_scalar_reference():
    layer = KANLayer(3, 2)
    x = torch.linspace(-1.0, 1.0, 41).reshape(-1, 1).repeat(1, 3)
    fast, recursion = layer.basis(x), layer.cox_de_boor(x)
    torch.testing.assert_close(fast, recursion, atol=1e-6, rtol=0)
    knots = layer.knots.tolist()
    for row in (0, 7, 20, 33):
        value = float(x[row, 0])
        reference = [scalar_bspline(value, knots, c, 3) for c in range(8)]
        expected = torch.tensor(reference, dtype=torch.float64)
        torch.testing.assert_close(fast[row, 0].double(), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("value", [-1.0, 1.0, 1.5, -3.0, 2.2, 1e6])
def test_basis_is_a_partition_of_unity_on_and_beyond_the_grid(value):
    # On the upper knot and outside the grid the spline is held at its boundary value: never an all-zero basis.
    layer = KANLayer(1, 1)
    b = layer.basis(torch.tensor([[value]]))
    assert float(b.sum()) == pytest.approx(1.0, abs=1e-6)
    inside = layer.basis(torch.tensor([[max(-1.0, min(1.0, value))]]))
    torch.testing.assert_close(b, inside)


@torch.no_grad()
def test_edges_sum_to_layer_output_and_match_definition():
    torch.manual_seed(0)
    layer = KANLayer(4, 3)
    x = torch.rand(5, 4) * 2 - 1
    phi = layer.edges(x)
    assert phi.shape == (5, 3, 4)
    torch.testing.assert_close(phi.sum(-1), layer(x))
    # phi_ji(x) = w_base·silu(x) + w_scale·Σ_c c_jic B_c(x), edge by edge
    j, i, b = 2, 1, 3
    spline = float((layer.spline_weight[j, i] * layer.basis(x)[b, i]).sum())
    xv = float(x[b, i])
    expected = float(layer.base_weight[j, i]) * xv / (1 + math.exp(-xv)) + float(layer.spline_scale[j, i]) * spline
    assert float(phi[b, j, i]) == pytest.approx(expected, abs=1e-6)


def test_dueling_combination():
    torch.manual_seed(1)
    model = PAEKAN(8, 5)
    trace = model.trace(torch.rand(4, 8) * 2 - 1)
    value, advantage = trace.value_edges.sum(-1), trace.advantage_edges.sum(-1)
    torch.testing.assert_close(trace.q, value + advantage - advantage.mean(-1, keepdim=True))
    torch.testing.assert_close(trace.q.mean(-1, keepdim=True), value)  # mean_a Q_a = V, by eq. 2


def test_uniform_gate_is_identity_and_gate_scales_inputs():
    model = PAEKAN(6, 3)
    torch.testing.assert_close(model.gate.gate(), torch.ones(6))
    reference = PAEKAN(6, 3, gate=False)
    reference.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("gate")})
    s = torch.rand(3, 6) * 2 - 1
    torch.testing.assert_close(model(s), reference(s))
    with torch.no_grad():
        model.gate.logits.fill_(10.0)  # g → λ = 2
    torch.testing.assert_close(model(s), reference(2 * s * torch.sigmoid(torch.tensor(10.0))))


def test_gate_init_from_importance_is_min_max_logit_and_finite():
    u = torch.tensor([0.0, 0.5, 1.0, 2.0])
    z = gate_logits_from_importance(u, clip=1e-2)
    assert torch.isfinite(z).all()
    scaled = torch.sigmoid(z)
    torch.testing.assert_close(scaled[1:3], torch.tensor([0.25, 0.5]), atol=1e-6, rtol=0)
    assert float(scaled[0]) == pytest.approx(1e-2) and float(scaled[-1]) == pytest.approx(1 - 1e-2)
    model = PAEKAN(4, 3)
    model.gate.init_from_importance(u)
    gate = model.gate.gate()
    assert torch.all(gate[1:] >= gate[:-1]), "more important features get a larger gate"
    torch.testing.assert_close(gate[2], torch.tensor(1.0), atol=1e-5, rtol=0)  # ũ = 0.5 → g = λ·0.5 = 1


def test_constant_importance_does_not_produce_nan():
    z = gate_logits_from_importance(torch.full((5,), 0.3))
    assert torch.isfinite(z).all()


def test_build_model_round_trip():
    for model in (PAEKAN(36, 5, gate=False), MLPQNetwork(42, 5, dueling=True), MLPQNetwork(36, 3, hidden=(32,))):
        rebuilt = build_model(model.config)
        rebuilt.load_state_dict(model.state_dict())
        s = torch.rand(2, model.n_features)
        torch.testing.assert_close(rebuilt(s), model(s))
    with pytest.raises(ValueError, match="unknown model kind"):
        build_model({"kind": "transformer"})


@pytest.mark.parametrize("order", [1, 2, 4])
def test_other_spline_orders_are_real_b_splines_and_explainable(order):
    """spline_order is a real option: the closed-form basis equals the recursion, and LRP-KAN the slow loop."""
    from agrl_ros.attribution import lrp, lrp_reference
    from agrl_ros.inference import NumpyPAEKAN

    layer = KANLayer(3, 2, spline_order=order)
    x = torch.linspace(-1.3, 1.3, 97).reshape(-1, 1).repeat(1, 3)
    torch.testing.assert_close(layer.basis(x), layer.cox_de_boor(x), atol=1e-6, rtol=0)
    torch.testing.assert_close(layer.basis(x).sum(-1), torch.ones(97, 3), atol=1e-6, rtol=0)
    assert layer.spline_weight.shape[-1] == 5 + order
    torch.manual_seed(order)
    model = PAEKAN(6, 3, spline_order=order)
    state = torch.rand(6) * 2 - 1
    slow = lrp_reference(model, state).float()
    torch.testing.assert_close(lrp(model, state.unsqueeze(0))[0], slow, atol=1e-4, rtol=1e-3)
    fast = NumpyPAEKAN(model).q_values(state.numpy()[None])
    q = model(state.unsqueeze(0))[0].detach()
    torch.testing.assert_close(torch.as_tensor(fast, dtype=torch.float32).reshape(-1), q, atol=1e-5, rtol=1e-5)
