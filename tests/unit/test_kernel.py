"""The fused decision kernel equals the NumPy reference path, draws the same noise, follows the live weights,
is loaded from numba's cache, and falls back to the NumPy path (logged once) when it cannot be used.

The tight comparisons feed the reference float64 states, which makes ``NumpyPAEKAN`` a float64 computation
on the same float32 weights: the float32 NumPy path is itself only good to ~1e-4 relative in relevance where
a hidden activation is ~1e-3 (LRP divides by it), so it is compared with looser bounds and on the decisions.
"""

from __future__ import annotations

import copy
import logging
import subprocess
import sys

import numpy as np
import pytest
import torch

from agrl_ros import inference
from agrl_ros.attribution import absorbed_reference, vanishing_hidden_state
from agrl_ros.exploration import (
    AttributionGuidedPolicy,
    argmax_random_ties,
    attribution_change,
    perturb,
    perturb_with,
    perturbation_noise,
)
from agrl_ros.inference import NumpyPAEKAN, make_engine
from agrl_ros.models import PAEKAN

kernel = pytest.importorskip("agrl_ros.kernel", reason="numba is not installed")

FEATURES = ("presence", "x", "y", "vx", "vy", "ax")
NAMES = [f"v{slot}.{feature}" for slot in range(6) for feature in FEATURES]
METRICS = ("euclidean", "cosine", "signflip", "topk")


def trained_like(model: PAEKAN, seed: int) -> PAEKAN:
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


def states_for(model: PAEKAN, n: int = 256, seed: int = 0) -> np.ndarray:
    states = np.random.default_rng(seed).uniform(-1.2, 1.2, (n, model.n_features)).astype(np.float32)
    states[:, ::6] = (states[:, ::6] > 0).astype(np.float32)  # presence flags
    states[0] = 1.0  # the upper knot
    return states


def clear_of_zero(
    model: PAEKAN, states: np.ndarray, bound: float = 1e-3, reference: np.ndarray | None = None
) -> np.ndarray:
    """States whose LRP denominators are all > bound: the hidden activations |h_k| (the paper's rule), or their
    differences from the reference's, |h_k(s) − h_k(x₀)| (``lrp-ref``). LRP divides by them."""
    rows = np.asarray(states, np.float64).reshape(-1, model.n_features)
    if reference is not None:
        rows = np.vstack([rows, reference])
    with torch.no_grad():
        hidden = model.trace(torch.from_numpy(rows).to(torch.float32)).hidden.numpy()
    if reference is not None:
        hidden = hidden[:-1] - hidden[-1]
    return np.abs(hidden).min(-1) > bound


def next_perturbed_state(policy: AttributionGuidedPolicy, state: np.ndarray) -> np.ndarray:
    """The s̃ that ``policy.decide(state, ...)`` will use: its draws (explore, then noise) on a copy of its RNG."""
    rng = copy.deepcopy(policy.rng)
    rng.random()
    noise = rng.standard_normal((1, state.size), dtype=np.float32)
    return perturb_with(state.reshape(1, -1), noise, policy.sigma, policy.perturbation)


def assert_relevance_close(fast: np.ndarray, slow: np.ndarray, rtol: float) -> None:
    """Relative to each attribution's size: an entry that cancels to ~0 is held to rtol · max |r|."""
    scale = np.abs(slow).max(-1, keepdims=True)
    np.testing.assert_array_less(np.abs(fast - slow), rtol * (np.abs(slow) + scale) + 1e-30)


@pytest.fixture(autouse=True)
def fresh_engine_choice():
    """Each test decides the engine anew (the choice is cached per process) and leaves no choice behind."""
    inference.fused_engine_class.cache_clear()
    yield
    inference.fused_engine_class.cache_clear()


@pytest.mark.parametrize(
    "model",
    [
        PAEKAN(36, 3),
        PAEKAN(42, 5, gate=False),
        PAEKAN(20, 4, hidden=8, grid_size=7),
        PAEKAN(36, 3, gate_scale=1.0),
        PAEKAN(36, 3, gate_scale=4.0),
    ],
    ids=["paekan", "kan-idrl", "wider-finer", "gate-scale-1", "gate-scale-4"],
)
def test_kernel_equals_the_numpy_reference(model):
    model = trained_like(model, 0)
    fused, reference = kernel.FusedPAEKAN(model), NumpyPAEKAN(model)
    states = states_for(model)
    out, ref = fused(states), reference(states.astype(np.float64))
    np.testing.assert_allclose(out.q, ref.q, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(fused.q_values(states), out.q)  # the Q-only kernel is the same pass
    clear = clear_of_zero(model, states)
    assert clear.sum() > 200
    assert_relevance_close(out.relevance[clear], ref.relevance[clear], 1e-5)
    # the production float32 NumPy path: float32 rounding, amplified where some |h_k| is small
    f32 = reference(states)
    np.testing.assert_allclose(out.q, f32.q, rtol=1e-5, atol=1e-5)
    well_clear = clear_of_zero(model, states, 1e-2)
    assert_relevance_close(out.relevance[well_clear], f32.relevance[well_clear], 1e-4)


def test_relevance_plus_residual_is_q_where_a_hidden_activation_vanishes():
    model = trained_like(PAEKAN(36, 3), 7)
    fused = kernel.FusedPAEKAN(model)
    vanishing = []
    for s in states_for(model, 16, seed=8):
        try:
            vanishing.append(vanishing_hidden_state(model, torch.from_numpy(s)).numpy())
        except ValueError:
            continue
    states = np.concatenate([np.stack(vanishing[:4]), states_for(model, 32, seed=9)])
    noise = np.random.default_rng(0).standard_normal(states.shape, dtype=np.float32)
    batch, decided = fused(states), fused.decision(states, noise, np.full(36, 0.02, np.float32))
    for out in (batch, decided):
        total = out.relevance.astype(np.float64).sum(-1) + out.residual
        np.testing.assert_array_less(np.abs(total - out.q), 1e-6 * (np.abs(out.q) + np.abs(out.residual)) + 1e-12)
    assert (np.abs(batch.residual[:4]) / np.abs(batch.q[:4])).max() > 1e-2, "the stabiliser absorbed a clear share"
    for b in range(6):  # the float64 explicit loop's absorption, to the float32 rounding of the stored relevances
        expected = absorbed_reference(model, torch.from_numpy(states[b])).numpy()
        bound = 1e-6 * np.abs(batch.relevance[b]).sum(-1) + 1e-5
        np.testing.assert_array_less(np.abs(batch.residual[b] - expected), bound)


def empty_road(model: PAEKAN) -> np.ndarray:
    x0 = np.zeros(model.n_features, np.float32)
    x0[0] = 1.0  # ego.presence
    return x0


@pytest.mark.parametrize(
    "model",
    [PAEKAN(36, 3), PAEKAN(42, 5, gate=False), PAEKAN(20, 4, hidden=8, grid_size=7)],
    ids=["paekan", "kan-idrl", "wider-finer"],
)
def test_reference_rule_equals_the_numpy_reference(model):
    model = trained_like(model, 10)
    fused, reference = kernel.FusedPAEKAN(model), NumpyPAEKAN(model)
    rng = np.random.default_rng(1)
    for x0 in (empty_road(model), rng.uniform(-1, 1, model.n_features).astype(np.float32)):
        states = states_for(model, 128, seed=11)
        at_reference = rng.random(states.shape) < 0.3  # absent vehicles under the empty road, say
        states[at_reference] = np.broadcast_to(x0, states.shape)[at_reference]
        out, ref = fused(states, x0), reference(states.astype(np.float64), x0)
        np.testing.assert_array_equal(out.q, fused(states).q)
        clear = clear_of_zero(model, states, 1e-3, reference=x0)
        assert clear.sum() > 100
        assert_relevance_close(out.relevance[clear], ref.relevance[clear], 1e-5)
        np.testing.assert_allclose(out.residual[clear], ref.residual[clear], rtol=1e-4, atol=1e-4)
        total = out.relevance.astype(np.float64).sum(-1) + out.residual
        np.testing.assert_array_less(np.abs(total - out.q), 1e-6 * (np.abs(out.q) + np.abs(out.residual)) + 1e-12)
        equal = states == x0  # a feature at its reference value gets exactly nothing, for every action
        assert equal.sum() > 100 and np.all(out.relevance.transpose(0, 2, 1)[equal] == 0.0)


def test_decision_with_a_reference_explains_by_it_and_explores_by_the_paper_rule():
    model = trained_like(PAEKAN(36, 3), 12)
    fused = kernel.FusedPAEKAN(model)
    sigma = np.tile(np.array([0.0, 0.03, 0.03, 0.02, 0.02, 0.01], np.float32), 6)
    states = states_for(model, 64, seed=13)
    noise = np.random.default_rng(3).standard_normal(states.shape, dtype=np.float32)
    x0 = empty_road(model)
    paper, by_reference = fused.decision(states, noise, sigma), fused.decision(states, noise, sigma, reference=x0)
    for field in ("q", "relevance_perturbed", "attribution_change"):  # exploration's arrays: the same bits
        np.testing.assert_array_equal(getattr(by_reference, field), getattr(paper, field))
    batch = fused(states, x0)
    np.testing.assert_array_equal(by_reference.relevance, batch.relevance)
    np.testing.assert_array_equal(by_reference.residual, batch.residual)
    np.testing.assert_array_equal(paper.relevance, fused(states).relevance)
    with pytest.raises(ValueError, match="reference must be"):
        fused(states, x0[:-1])


def test_batch_mode_equals_one_state_at_a_time():
    model = trained_like(PAEKAN(36, 3), 1)
    fused = kernel.FusedPAEKAN(model)
    states = states_for(model, 64)
    batch = fused(states)
    for b in range(0, 64, 7):
        one = fused(states[b : b + 1])
        np.testing.assert_array_equal(one.q[0], batch.q[b])
        np.testing.assert_array_equal(one.relevance[0], batch.relevance[b])
        np.testing.assert_array_equal(one.residual[0], batch.residual[b])


@pytest.mark.parametrize(("metric", "form"), [(m, "additive") for m in METRICS] + [("euclidean", "multiplicative")])
def test_fused_decision_equals_the_reference_at_s_and_s_tilde(metric, form):
    model = trained_like(PAEKAN(36, 3), 2)
    fused, reference = kernel.FusedPAEKAN(model), NumpyPAEKAN(model)
    sigma = np.tile(np.array([0.0, 0.03, 0.03, 0.02, 0.02, 0.01], np.float32), 6)
    states = states_for(model, 128, seed=3)
    noise = np.random.default_rng(9).standard_normal(states.shape, dtype=np.float32)
    out = fused.decision(states, perturbation_noise(states, noise, form), sigma, metric)
    q, r, r_tilde = out.q, out.relevance, out.relevance_perturbed
    perturbed = perturb(states, sigma, np.random.default_rng(9), form)  # the same draws, the policy's own s̃
    ref, ref_tilde = reference(states.astype(np.float64)), reference(perturbed.astype(np.float64))
    clear = clear_of_zero(model, states) & clear_of_zero(model, perturbed)
    assert clear.sum() > 100
    np.testing.assert_allclose(q, ref.q, rtol=1e-6, atol=1e-6)
    assert_relevance_close(r[clear], ref.relevance[clear], 1e-5)
    assert_relevance_close(r_tilde[clear], ref_tilde.relevance[clear], 1e-5)
    expected = attribution_change(ref.relevance.astype(np.float64), ref_tilde.relevance.astype(np.float64), metric)
    np.testing.assert_allclose(out.attribution_change[clear], expected[clear], rtol=1e-5, atol=1e-7)
    # D is the metric of the arrays it returns (exactly, for the counting metrics)
    own = attribution_change(r.astype(np.float64), r_tilde.astype(np.float64), metric)
    np.testing.assert_allclose(out.attribution_change, own, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(out.residual, fused(states).residual)  # the same pass as the batch mode
    rng_a, rng_b = np.random.default_rng(0), np.random.default_rng(0)
    chosen = [argmax_random_ties(d, rng_a) for d in out.attribution_change[clear]]
    assert chosen == [argmax_random_ties(d, rng_b) for d in expected[clear].astype(np.float32)]


@pytest.mark.parametrize(
    ("metric", "rule", "settings"),
    [
        ("euclidean", "lrp", {}),
        ("topk", "lrp", {}),
        ("euclidean", "lrp-ref", {}),
        ("euclidean", "lrp", {"perturbation": "multiplicative"}),
        ("euclidean", "lrp", {"pick": "sample"}),
    ],
    ids=["agrl", "topk", "lrp-ref", "multiplicative", "sample-pick"],
)
def test_policy_decisions_and_draws_are_the_same_on_both_paths(metric, rule, settings):
    torch.manual_seed(0)  # the model must not depend on what ran before in this process
    model = trained_like(PAEKAN(36, 3), 4)
    fast = AttributionGuidedPolicy(model, NAMES, metric=metric, seed=11, attribution=rule, **settings)
    slow = AttributionGuidedPolicy(model, NAMES, metric=metric, seed=11, attribution=rule, **settings)
    slow.engine = NumpyPAEKAN(model)
    assert isinstance(fast.engine, kernel.FusedPAEKAN)
    states = states_for(model, 96, seed=5)
    # compare relevances only where every LRP denominator is clear of 0: at s (against x₀ under lrp-ref) and at s̃
    clear = clear_of_zero(model, states, 1e-2) & clear_of_zero(model, states, 1e-2, fast.reference)
    explored = compared = 0
    for s, ok in zip(states, clear, strict=True):
        ok = ok and clear_of_zero(model, next_perturbed_state(fast, s), 1e-2)[0]
        compared += ok
        a, b = fast.decide(s, epsilon=0.5), slow.decide(s, epsilon=0.5)
        assert (a.action, a.explored) == (b.action, b.explored)
        np.testing.assert_allclose(a.q, b.q, rtol=1e-5, atol=1e-5)
        if ok:
            assert_relevance_close(a.relevance, b.relevance, 1e-4)
            assert_relevance_close(a.relevance_perturbed, b.relevance_perturbed, 1e-4)
            np.testing.assert_allclose(a.residual, b.residual, rtol=1e-4, atol=1e-4)
        explored += a.explored
    assert 20 < explored < 76, "both kinds of step were exercised"
    assert compared >= 24, f"relevances compared on {compared} of 96 states"
    assert fast.rng.bit_generator.state == slow.rng.bit_generator.state, "the same draws, in the same order"


def test_one_decision_is_one_kernel_call(monkeypatch):
    model = trained_like(PAEKAN(36, 3), 6)
    policy = AttributionGuidedPolicy(model, NAMES, seed=0)
    calls: list[tuple[int, ...]] = []
    fused = policy.engine.decision
    monkeypatch.setattr(policy.engine, "decision", lambda s, *rest: calls.append(s.shape) or fused(s, *rest))

    def batch_of_two(self: object, states: np.ndarray) -> None:  # the NumPy-style path must not run
        raise AssertionError("forward + LRP of [s; s̃] called")

    monkeypatch.setattr(kernel.FusedPAEKAN, "__call__", batch_of_two)
    decision = policy.decide(states_for(model, 1)[0], epsilon=1.0)
    assert calls == [(1, 36)], "s, s̃, every action's relevance and D_a in one call"
    assert decision.explored and decision.attribution_change.shape == (3,)


def test_kernel_sees_optimiser_steps_and_loaded_weights():
    torch.manual_seed(1)
    model = PAEKAN(36, 3)
    policy = AttributionGuidedPolicy(model, NAMES, seed=0)
    assert isinstance(policy.engine, kernel.FusedPAEKAN)
    s = np.random.default_rng(0).uniform(-1, 1, (4, 36)).astype(np.float32)
    before = policy.engine(s).q.copy()
    optimiser = torch.optim.Adam(model.parameters(), lr=0.05)
    model(torch.from_numpy(s)).sum().backward()
    optimiser.step()
    with torch.no_grad():
        expected = model(torch.from_numpy(s)).numpy()
    assert not np.allclose(before, expected)
    np.testing.assert_allclose(policy.engine(s).q, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(policy.decide(s[0], epsilon=1.0).q, expected[0], rtol=1e-5, atol=1e-5)
    model.load_state_dict(PAEKAN(36, 3).state_dict())
    with torch.no_grad():
        expected = model(torch.from_numpy(s)).numpy()
    np.testing.assert_allclose(policy.q_values(s[1]), expected[1], rtol=1e-5, atol=1e-5)


@pytest.mark.processes
def test_kernel_is_loaded_from_the_cache_in_a_new_process():
    code = (
        "import agrl_ros.kernel as k; print(sum(f.stats.cache_hits.total() for f in "
        "(k.q_kernel, k.attribute_kernel, k.decision_kernel)), sum(f.stats.cache_misses.total() for f in "
        "(k.q_kernel, k.attribute_kernel, k.decision_kernel)))"
    )
    hits, misses = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout.split()
    assert (int(hits), int(misses)) == (3, 0), "this process compiled the kernels; a new one only loads them"


def test_environment_variable_selects_the_numpy_path_and_says_so_once(monkeypatch, caplog):
    monkeypatch.setenv(inference.KERNEL_ENV, "numpy")
    model = PAEKAN(36, 3)
    with caplog.at_level(logging.INFO, logger="agrl_ros.inference"):
        engines = [make_engine(model) for _ in range(3)]
        policy = AttributionGuidedPolicy(model, NAMES, seed=0)
    assert all(type(e) is NumpyPAEKAN for e in engines) and type(policy.engine) is NumpyPAEKAN
    assert [r.getMessage() for r in caplog.records] == ["AGRL_KERNEL=numpy: decisions run on the NumPy path"]
    assert policy.decide(np.zeros(36, np.float32), epsilon=1.0).attribution_change.shape == (3,)


def test_missing_numba_falls_back_to_the_numpy_path(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba raises ImportError
    monkeypatch.delitem(sys.modules, "agrl_ros.kernel")
    with caplog.at_level(logging.WARNING, logger="agrl_ros.inference"):
        policy = AttributionGuidedPolicy(PAEKAN(36, 3), NAMES, seed=0)
        AttributionGuidedPolicy(PAEKAN(36, 3), NAMES, seed=1)
    assert type(policy.engine) is NumpyPAEKAN
    assert len(caplog.records) == 1, "logged once"
    assert "unavailable (ModuleNotFoundError: import of numba" in caplog.records[0].getMessage()
    decision = policy.decide(np.zeros(36, np.float32), epsilon=1.0)
    assert decision.relevance.shape == (3, 36)


@pytest.mark.parametrize(
    ("model", "reason"),
    [(PAEKAN(36, 3).double(), "float32"), (PAEKAN(36, 3, spline_order=2), "cubic")],
    ids=["float64", "quadratic-splines"],
)
def test_models_the_kernel_is_not_built_for_run_on_the_numpy_path(caplog, model, reason):
    with caplog.at_level(logging.WARNING, logger="agrl_ros.inference"):
        engine = make_engine(model)
    assert type(engine) is NumpyPAEKAN and reason in caplog.text


def test_cache_falls_back_to_a_temporary_directory_when_nothing_else_is_writable(monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(kernel, "_can_write", lambda path: False)
    kernel._cache_dir_fallback()
    assert "agrl_ros-numba-" in numba.config.CACHE_DIR
    monkeypatch.setattr(numba.config, "CACHE_DIR", "/somewhere/chosen")
    kernel._cache_dir_fallback()
    assert numba.config.CACHE_DIR == "/somewhere/chosen", "NUMBA_CACHE_DIR is the user's choice"
