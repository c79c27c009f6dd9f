"""The NumPy inference path equals the torch model and LRP-KAN, and follows the weights as they train."""

import copy

import numpy as np
import torch

from agrl_ros.attribution import attribute, lrp, reference_state, vanishing_hidden_state
from agrl_ros.inference import NumpyPAEKAN
from agrl_ros.models import PAEKAN


def test_numpy_path_equals_torch_forward_and_lrp():
    torch.manual_seed(0)
    for model in (PAEKAN(36, 3), PAEKAN(42, 5, gate=False)):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.3 * torch.randn_like(p))
        engine = NumpyPAEKAN(model)
        states = (torch.rand(64, model.n_features) * 2.4 - 1.2).numpy()  # some beyond the grid
        states[0] = 1.0  # the upper knot
        out = engine(states)
        with torch.no_grad():
            q = model(torch.from_numpy(states)).numpy()
        np.testing.assert_allclose(out.q, q, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(engine.q_values(states), out.q)  # the Q-only pass is the same pass
        # LRP divides by the hidden activations: compare where none is near zero (float32 rounding is amplified)
        clear = model.trace(torch.from_numpy(states)).hidden.abs().min(-1).values.detach().numpy() > 1e-2
        reference = lrp(model, torch.from_numpy(states)).numpy()
        np.testing.assert_allclose(out.relevance[clear], reference[clear], rtol=1e-4, atol=1e-4)
        assert clear.sum() > 40


def test_numpy_path_sees_optimiser_steps_and_loaded_weights():
    torch.manual_seed(1)
    model = PAEKAN(36, 3)
    engine = NumpyPAEKAN(model)
    s = np.random.default_rng(0).uniform(-1, 1, (4, 36)).astype(np.float32)
    before = engine(s).q.copy()
    optimiser = torch.optim.Adam(model.parameters(), lr=0.05)
    model(torch.from_numpy(s)).sum().backward()
    optimiser.step()
    after = engine(s).q
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, model(torch.from_numpy(s)).detach().numpy(), rtol=1e-5, atol=1e-5)
    model.load_state_dict(PAEKAN(36, 3).state_dict())
    np.testing.assert_allclose(engine(s).q, model(torch.from_numpy(s)).detach().numpy(), rtol=1e-5, atol=1e-5)


def test_float64_states_make_the_numpy_path_a_float64_reference():
    """What tests/unit/test_kernel.py compares the fused kernel with: the gate too in the states' precision."""
    torch.manual_seed(2)
    model = PAEKAN(36, 3)
    with torch.no_grad():
        model.gate.logits.add_(torch.randn(36))
    states = np.random.default_rng(1).uniform(-1, 1, (32, 36))
    double = copy.deepcopy(model).double()
    with torch.no_grad():
        q = double(torch.from_numpy(states)).numpy()
    out = NumpyPAEKAN(model)(states)
    np.testing.assert_allclose(out.q, q, rtol=1e-6, atol=1e-6)
    clear = double.trace(torch.from_numpy(states)).hidden.abs().min(-1).values.detach().numpy() > 1e-3
    reference = lrp(double, torch.from_numpy(states)).numpy()
    scale = np.abs(reference).max(-1, keepdims=True)
    np.testing.assert_array_less(np.abs(out.relevance - reference)[clear], (1e-5 * (np.abs(reference) + scale))[clear])


def test_relevance_plus_residual_is_q_on_the_numpy_path_where_a_hidden_activation_vanishes():
    torch.manual_seed(3)
    model = PAEKAN(36, 3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    candidates = torch.rand(16, 36) * 2 - 1
    vanishing = []
    for s in candidates:
        try:
            vanishing.append(vanishing_hidden_state(model, s).numpy())
        except ValueError:
            continue
    states = np.concatenate([np.stack(vanishing[:4]), candidates.numpy()])
    for dtype in (np.float32, np.float64):
        out = NumpyPAEKAN(model)(states.astype(dtype))
        assert out.residual.dtype == np.float32 and out.residual.shape == (20, 3)
        total = out.relevance.astype(np.float64).sum(-1) + out.residual
        np.testing.assert_array_less(np.abs(total - out.q), 1e-6 * (np.abs(out.q) + np.abs(out.residual)) + 1e-12)
        assert (np.abs(out.residual[:4]) / np.abs(out.q[:4])).max() > 1e-2, "the stabiliser absorbed a clear share"
        torch_residual = attribute(model, torch.from_numpy(states)).residual.numpy()
        np.testing.assert_allclose(out.residual[4:], torch_residual[4:], atol=1e-4)


def test_reference_rule_on_the_numpy_path_equals_torch():
    torch.manual_seed(4)
    model = PAEKAN(36, 3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    x0 = reference_state(
        [f"{slot}.{f}" for slot in ("ego", *"abcde") for f in ("presence", "x", "y", "vx", "vy", "ax")]
    )
    states = np.random.default_rng(2).uniform(-1, 1, (64, 36)).astype(np.float32)
    states[:, 6::6] = 0.0  # absent vehicles' presence, as in real states: equal to the reference
    engine = NumpyPAEKAN(model)
    out = engine(states, reference=x0)
    expected = attribute(model, torch.from_numpy(states), reference=x0)
    np.testing.assert_allclose(out.q, expected.q.numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.relevance, expected.relevance.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out.residual, expected.residual.numpy(), rtol=1e-4, atol=1e-4)
    total = out.relevance.astype(np.float64).sum(-1) + out.residual
    np.testing.assert_array_less(np.abs(total - out.q), 1e-6 * (np.abs(out.q) + np.abs(out.residual)) + 1e-12)
    assert np.abs(out.relevance[:, :, 6::6]).max() <= 1e-6 * np.abs(out.relevance).max(), "equal to x₀: none"
    assert not np.allclose(out.relevance, engine(states).relevance, atol=1e-3), "a rule of its own"
