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
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from agrl_ros.models import PAEKAN, KANTrace

EPSILON = 1e-6


def stabilise(z: Tensor, eps: float = EPSILON) -> Tensor:
    """z + ε·sign(z) with sign(0) = +1, so no denominator is ever zero (zennit's convention)."""
    return z + eps * torch.where(z >= 0, 1.0, -1.0)


def lrp_from_trace(trace: KANTrace, eps: float = EPSILON) -> Tensor:
    """LRP-KAN relevances ``[B, A, F]`` from a forward pass already computed (see ``PAEKAN.trace``)."""
    hidden_relevance = (
        trace.value_edges + trace.advantage_edges - trace.advantage_edges.mean(1, keepdim=True)
    )  # [B, A, H]: relevance of each hidden node for each Q_a; Σ_k equals Q_a exactly
    weights = hidden_relevance / stabilise(trace.hidden, eps).unsqueeze(1)  # R_k / a_k
    return torch.bmm(weights, trace.shared_edges)  # Σ_k (R_k / a_k)·phi_ki


def lrp(model: PAEKAN, states: Tensor, eps: float = EPSILON) -> Tensor:
    """Relevance of every input feature for every action's Q-value: ``[B, A, F]`` (eq. 12–13).

    Conservation: ``lrp(model, s).sum(-1)`` equals ``model(s)`` wherever no hidden activation is near 0.
    """
    with torch.no_grad():
        return lrp_from_trace(model.trace(states), eps)


@torch.no_grad()
def lrp_reference(model: PAEKAN, state: Tensor, eps: float = EPSILON) -> Tensor:
    """Slow, explicit LRP-KAN for one state ``[F]`` → ``[A, F]``: a loop over every edge with a scalar
    B-spline. It shares no arithmetic with the fast path and exists to check it."""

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

    def sign_stable(z: float) -> float:
        return z + eps * (1.0 if z >= 0 else -1.0)

    s = state.tolist()
    gate = model.gate.gate().tolist() if model.gate is not None else [1.0] * len(s)
    x = [g * v for g, v in zip(gate, s, strict=True)]
    n_hidden, n_actions = model.shared.out_features, model.n_actions
    phi1 = [[edge(model.shared, k, i, x[i]) for i in range(len(x))] for k in range(n_hidden)]
    hidden = [sum(row) for row in phi1]
    phi_v = [edge(model.heads, 0, k, hidden[k]) for k in range(n_hidden)]
    phi_a = [[edge(model.heads, 1 + a, k, hidden[k]) for k in range(n_hidden)] for a in range(n_actions)]
    out = torch.zeros(n_actions, len(x), dtype=torch.float64)
    for a in range(n_actions):
        for k in range(n_hidden):
            mean_a = sum(phi_a[j][k] for j in range(n_actions)) / n_actions
            r_k = phi_v[k] + phi_a[a][k] - mean_a  # relevance of hidden node k for Q_a
            for i in range(len(x)):
                out[a, i] += phi1[k][i] / sign_stable(hidden[k]) * r_k
    return out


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
