"""LRP-KAN attribution (paper §3.2.2, eq. 12–15).

A KAN node is a plain sum of its incoming edge functions, a_k = Σ_i phi_ki(a_i), so LRP-KAN hands node
k's relevance back to its inputs in proportion to their edge outputs (eq. 12–13):

    R_i = Σ_k phi_ki(a_i) / (Σ_i' phi_ki'(a_i') + ε·sign) · R_k

Through the dueling combination. Q_a = V + A_a − mean_j A_j is linear in the heads, and each head is a
single KAN layer whose output is the sum of its edges, so the relevance of hidden node k for Q_a is
exactly  phi^V_k + phi^A_ak − mean_j phi^A_jk : the same combination of the heads' own LRP relevances.

Through the prior-attention gate. The gate only rescales each feature (ŝ_i = g_i s_i), so relevance
passes through unchanged: the relevance computed for ŝ_i belongs to the raw feature s_i.

One propagation per action, all actions and the whole batch at once: ``[B, A, F]``.

Two rules (``RULES``). ``lrp`` is the paper's: it redistributes phi(x) itself, and since a KAN edge has
phi(0) ≠ 0, an input that is 0 (an absent vehicle, a centred value) still gets relevance. ``lrp-ref``, the
reference-point rule, redistributes the differences from a reference state x₀ instead, edge by edge:
Δphi_ki = phi_ki(x_i) − phi_ki(x₀_i), Δh_k = Σ_i Δphi_ki, ΔR_ak = R_ak(x) − R_ak(x₀), and
R_ai = Σ_k Δphi_ki / (Δh_k + ε·sign) · ΔR_ak. So Σ_i R_ai = Q_a(x) − Q_a(x₀) (less what ε absorbs), and a
feature equal to its reference value gets exactly 0. ΔR_ak / Δh_k is a finite-difference slope of the head,
bounded where Δh_k → 0, so the rule does not blow up like 1/h_k. x₀ is ``reference_state``: the empty road.

The residual. Σ_i R_i = Σ_k h_k / (h_k + ε·sign) · R_k, which is Q_a only where no |h_k| is near ε: the
stabiliser absorbs the rest. Every path therefore also returns, per action, residual_a = Q_a − Σ_i R_ai
(float64 sums of the returned float32 or float64 values), so that relevance + residual = Q holds to the
rounding of the residual itself, whatever the state. Under ``lrp-ref`` the residual is Q_a(x₀) plus what
ε absorbed: the part of Q that no feature's difference from x₀ carries.

One rule, four copies, held equal by tests (tests/unit/test_attribution, test_inference, test_kernel):

| what | here (torch, training path) | also in |
| --- | --- | --- |
| LRP-KAN relevance | ``lrp_from_trace`` | ``inference.NumpyPAEKAN.__call__`` (NumPy), ``kernel._relevance`` |
| residual | ``residual`` | ``inference.residual``, ``kernel._store`` |
| D_a (eq. 21, ablations) | — | ``exploration.attribution_change`` (NumPy), ``kernel._attribution_change`` |
| slow explicit references | ``lrp_reference``, ``absorbed_reference`` (a loop over every edge, scalar B-splines) | — |

The slow references are kept together at the end of this module; ``models.KANLayer.cox_de_boor`` is the
basis' own reference and ``inference.NumpyPAEKAN`` (run on float64 states) the compiled kernel's.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from agrl_ros.models import PAEKAN, KANTrace

EPSILON = 1e-6
RULES = ("lrp", "lrp-ref")  # the paper's LRP-KAN (eq. 12–13); the reference-point rule against the empty road
EGO_PRESENCE = "ego.presence"


def reference_state(feature_names: Sequence[str]) -> np.ndarray:
    """x₀ of ``lrp-ref``: the empty road. Every vehicle slot absent, which the observation writes as all zeros
    (presence 0, kinematics 0), and the ego present (``ego.presence`` 1) with its own kinematics at 0.

    Why this x₀ and not the feature-wise mean of real states: an absent vehicle's features equal it exactly, so
    they get no relevance (the mean's presence, e.g. 0.6, is no vehicle at all, and absent slots would get
    relevance again); ``ego.presence`` is 1 in every state and gets none; the centred 0 of the ego's kinematics
    is also the value the deletion checks and IntegratedGradients' baseline use; and it is fixed by the feature
    names alone, so the node, bags and every checkpoint of a scenario agree without shipping statistics.
    """
    x0 = np.zeros(len(feature_names), np.float32)
    if EGO_PRESENCE in feature_names:
        x0[list(feature_names).index(EGO_PRESENCE)] = 1.0
    return x0


def rule_reference(rule: str, feature_names: Sequence[str]) -> np.ndarray | None:
    """The reference the engines take for ``rule``: None for the paper's ``lrp``, x₀ for ``lrp-ref``."""
    if rule not in RULES:
        raise ValueError(f"unknown attribution rule {rule!r}; choose from {', '.join(RULES)}")
    return None if rule == "lrp" else reference_state(feature_names)


def stabilise(z: Tensor, eps: float = EPSILON) -> Tensor:
    """z + ε·sign(z) with sign(0) = +1, so no denominator is ever zero (zennit's convention)."""
    return z + eps * torch.where(z >= 0, 1.0, -1.0)


def lrp_from_trace(trace: KANTrace, eps: float = EPSILON, reference: KANTrace | None = None) -> Tensor:
    """LRP-KAN relevances ``[B, A, F]`` from a forward pass already computed (see ``PAEKAN.trace``); with
    ``reference`` (the trace of x₀, batch 1) the reference-point rule: every edge and node as its difference."""
    shared_edges, hidden = trace.shared_edges, trace.hidden
    value_edges, advantage_edges = trace.value_edges, trace.advantage_edges
    if reference is not None:
        shared_edges, hidden = shared_edges - reference.shared_edges, hidden - reference.hidden
        value_edges, advantage_edges = value_edges - reference.value_edges, advantage_edges - reference.advantage_edges
    hidden_relevance = (
        value_edges + advantage_edges - advantage_edges.mean(1, keepdim=True)
    )  # [B, A, H]: relevance of each hidden node for each Q_a; Σ_k equals Q_a (− Q_a(x₀)) exactly
    weights = hidden_relevance / stabilise(hidden, eps).unsqueeze(1)  # R_k / a_k
    return torch.bmm(weights, shared_edges)  # Σ_k (R_k / a_k)·phi_ki


class Attribution(NamedTuple):
    """Q ``[B, A]``, relevance ``[B, A, F]`` and residual ``[B, A]``: relevance.sum(-1) + residual = q."""

    q: Tensor
    relevance: Tensor
    residual: Tensor


def residual(q: Tensor, relevance: Tensor) -> Tensor:
    """Q_a − Σ_i R_ai summed in float64, in Q's dtype: the part of Q no feature carries (the ε stabiliser's)."""
    return (q.double() - relevance.double().sum(-1)).to(q.dtype)


def _traces(model: PAEKAN, states: Tensor, reference: Tensor | np.ndarray | None) -> tuple[KANTrace, KANTrace | None]:
    """The trace of ``states`` and, with a reference, of x₀: one forward pass of both, so that a feature equal to
    its reference value goes through the same arithmetic and gets exactly 0."""
    if reference is None:
        return model.trace(states), None
    both = model.trace(torch.cat([states, torch.as_tensor(reference).to(states).reshape(1, -1)]))
    parts = [getattr(both, f.name) for f in dataclasses.fields(both)]
    return KANTrace(*(p[:-1] for p in parts)), KANTrace(*(p[-1:] for p in parts))


def attribute(
    model: PAEKAN, states: Tensor, eps: float = EPSILON, reference: Tensor | np.ndarray | None = None
) -> Attribution:
    """Q, LRP-KAN relevance and the residual of every state, for every action (torch: the training path);
    ``reference`` x₀ [F] for the reference-point rule (``rule_reference``)."""
    with torch.no_grad():
        trace, at_reference = _traces(model, states, reference)
        relevance = lrp_from_trace(trace, eps, at_reference)
        return Attribution(trace.q, relevance, residual(trace.q, relevance))


def lrp(model: PAEKAN, states: Tensor, eps: float = EPSILON, reference: Tensor | np.ndarray | None = None) -> Tensor:
    """Relevance of every input feature for every action's Q-value: ``[B, A, F]`` (eq. 12–13; with
    ``reference`` x₀ the reference-point rule).

    Conservation: ``lrp(model, s).sum(-1)`` equals ``model(s)`` (``model(s) − model(x₀)``) wherever no hidden
    activation (difference) is near 0; ``attribute`` also returns the residual that makes it exact everywhere.
    """
    with torch.no_grad():
        trace, at_reference = _traces(model, states, reference)
        return lrp_from_trace(trace, eps, at_reference)


# ----------------------------------------------------------------------------------------------------------
# Slow explicit references: share no arithmetic with the fast paths above, exist to check them.


def _explicit_pass(model: PAEKAN, state: Tensor) -> tuple[list, list, list, list]:
    """The forward pass of one state ``[F]`` edge by edge with a scalar B-spline recursion, in Python floats:
    phi of the shared layer [H][F], hidden [H], phi of V [H] and of A [A][H]."""

    def bspline(x: float, knots: list[float], c: int, order: int) -> float:
        if order == 0:
            return 1.0 if knots[c] <= x < knots[c + 1] else 0.0
        left = (x - knots[c]) / (knots[c + order] - knots[c]) * bspline(x, knots, c, order - 1)
        right = (knots[c + order + 1] - x) / (knots[c + order + 1] - knots[c + 1]) * bspline(x, knots, c + 1, order - 1)
        return left + right

    def edge(layer, j: int, i: int, x: float) -> float:
        lo, hi = layer.grid_range
        xc = min(max(x, lo), hi)
        knots = layer.knots.tolist()
        n_basis = layer.spline_weight.shape[-1]
        order = layer.spline_order
        spline = sum(float(layer.spline_weight[j, i, c]) * bspline(xc, knots, c, order) for c in range(n_basis))
        silu = x / (1.0 + math.exp(-x))
        return float(layer.base_weight[j, i]) * silu + float(layer.spline_scale[j, i]) * spline

    s = state.tolist()
    gate = model.gate.gate().tolist() if model.gate is not None else [1.0] * len(s)
    x = [g * v for g, v in zip(gate, s, strict=True)]
    n_hidden, n_actions = model.shared.out_features, model.n_actions
    phi1 = [[edge(model.shared, k, i, x[i]) for i in range(len(x))] for k in range(n_hidden)]
    hidden = [sum(row) for row in phi1]
    phi_v = [edge(model.heads, 0, k, hidden[k]) for k in range(n_hidden)]
    phi_a = [[edge(model.heads, 1 + a, k, hidden[k]) for k in range(n_hidden)] for a in range(n_actions)]
    return phi1, hidden, phi_v, phi_a


def _hidden_relevance(phi_v: list, phi_a: list, a: int, k: int) -> float:
    """Relevance of hidden node k for Q_a: phi^V_k + phi^A_ak − mean_j phi^A_jk."""
    return phi_v[k] + phi_a[a][k] - sum(row[k] for row in phi_a) / len(phi_a)


def _sign_stable(z: float, eps: float) -> float:
    return z + eps * (1.0 if z >= 0 else -1.0)


def _explicit_differences(model: PAEKAN, state: Tensor, reference: Tensor | np.ndarray | None) -> tuple:
    """The explicit pass at ``state``, each quantity less its value at ``reference`` (unchanged without one)."""
    phi1, hidden, phi_v, phi_a = _explicit_pass(model, state)
    if reference is None:
        return phi1, hidden, phi_v, phi_a, [0.0] * len(phi_a)
    phi1_0, hidden_0, phi_v0, phi_a0 = _explicit_pass(model, torch.as_tensor(reference, dtype=state.dtype))
    n_hidden = len(hidden)
    q_0 = [sum(_hidden_relevance(phi_v0, phi_a0, a, k) for k in range(n_hidden)) for a in range(len(phi_a))]
    phi1 = [[v - v0 for v, v0 in zip(row, row0, strict=True)] for row, row0 in zip(phi1, phi1_0, strict=True)]
    hidden = [h - h0 for h, h0 in zip(hidden, hidden_0, strict=True)]
    phi_v = [v - v0 for v, v0 in zip(phi_v, phi_v0, strict=True)]
    phi_a = [[v - v0 for v, v0 in zip(row, row0, strict=True)] for row, row0 in zip(phi_a, phi_a0, strict=True)]
    return phi1, hidden, phi_v, phi_a, q_0


@torch.no_grad()
def lrp_reference(
    model: PAEKAN, state: Tensor, eps: float = EPSILON, reference: Tensor | np.ndarray | None = None
) -> Tensor:
    """Slow, explicit LRP-KAN for one state ``[F]`` → ``[A, F]`` (with ``reference`` x₀: the reference-point
    rule): a loop over every edge with a scalar B-spline. It shares no arithmetic with the fast paths and
    exists to check them."""
    phi1, hidden, phi_v, phi_a, _ = _explicit_differences(model, state, reference)
    out = torch.zeros(len(phi_a), len(phi1[0]), dtype=torch.float64)
    for a in range(len(phi_a)):
        for k in range(len(hidden)):
            r_k = _hidden_relevance(phi_v, phi_a, a, k)
            for i in range(len(phi1[0])):
                out[a, i] += phi1[k][i] / _sign_stable(hidden[k], eps) * r_k
    return out


@torch.no_grad()
def absorbed_reference(
    model: PAEKAN, state: Tensor, eps: float = EPSILON, reference: Tensor | np.ndarray | None = None
) -> Tensor:
    """The residual of one state, per action ``[A]``, explicitly: what the stabiliser absorbs,
    Σ_k R_ak − Σ_i R_ai = Σ_k R_ak · ε·sign(h_k) / (h_k + ε·sign(h_k)), plus Q_a(x₀) under the reference rule."""
    phi1, hidden, phi_v, phi_a, q_0 = _explicit_differences(model, state, reference)
    out = torch.tensor(q_0, dtype=torch.float64)
    for a in range(len(phi_a)):
        for k, h in enumerate(hidden):
            out[a] += _hidden_relevance(phi_v, phi_a, a, k) * (_sign_stable(h, eps) - h) / _sign_stable(h, eps)
    return out


@torch.no_grad()
def vanishing_hidden_state(model: PAEKAN, state: Tensor, tol: float = 1e-9) -> Tensor:
    """``state`` [F] with one feature moved (bisection, in float64) until some hidden activation is within
    ``tol`` of 0: the stabiliser's worst case, constructed. ValueError if no single feature takes one through 0."""
    double = copy.deepcopy(model).double()
    base = state.detach().double()
    n_features = base.numel()
    grid = torch.linspace(-1.0, 1.0, 41, dtype=torch.float64)
    scan = base.repeat(n_features, grid.numel(), 1)  # [feature moved, grid point, F]
    scan[torch.arange(n_features), :, torch.arange(n_features)] = grid
    h = double.trace(scan.reshape(-1, n_features)).hidden.reshape(n_features, grid.numel(), -1)
    crossings = (h[:, :-1] * h[:, 1:] < 0).nonzero()  # (feature, grid interval, unit)
    if not len(crossings):
        raise ValueError("no single feature of this state takes a hidden activation through 0")
    feature, j, unit = (int(v) for v in crossings[0])
    lo, hi, h_lo = float(grid[j]), float(grid[j + 1]), float(h[feature, j, unit])
    s = base.clone()
    for _ in range(200):
        s[feature] = (lo + hi) / 2
        h_mid = float(double.trace(s[None]).hidden[0, unit])
        if abs(h_mid) < tol:
            break
        if (h_mid < 0) == (h_lo < 0):
            lo, h_lo = float(s[feature]), h_mid
        else:
            hi = float(s[feature])
    return s.to(state.dtype)


def global_importance(relevance: Tensor) -> Tensor:
    """Eq. 15: u_i = (1/M) Σ_m |r_i^(m)| for local attribution vectors ``[M, F]``."""
    return relevance.abs().mean(0)


def global_importance_of_policy(model: PAEKAN, states: Tensor, batch_size: int = 4096) -> Tensor:
    """Eq. 14–15 over M states for a trained policy; r^(m) is the relevance of its greedy action in state m."""
    greedy_relevance = []
    with torch.no_grad():
        for chunk in states.split(batch_size):
            trace = model.trace(chunk)
            greedy = trace.q.argmax(-1)
            greedy_relevance.append(lrp_from_trace(trace)[torch.arange(chunk.shape[0]), greedy])
    return global_importance(torch.cat(greedy_relevance))
