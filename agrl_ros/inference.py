"""The per-step inference path: PAE-KAN forward pass and LRP-KAN in NumPy, on live views of the torch weights.

At batch 1 or 2 a PAE-KAN forward pass is ~50,000 floating-point operations, and torch's per-operator
dispatch (a few µs each, ~70 operators) costs several times the arithmetic. NumPy's per-call overhead is
far lower, so the decision path (Algorithm 1 at every step, in training and in the decision node) runs
here, while training (batch 256, autograd) stays in torch.

The arrays are views of the torch parameters (``Tensor.numpy()`` shares memory), so optimiser steps and
``load_state_dict`` (both in place) are seen without copying. The maths is ``models.KANLayer.edges`` /
``PAEKAN.trace`` and ``attribution.lrp_from_trace``; tests hold the two paths equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agrl_ros.attribution import EPSILON
from agrl_ros.models import PAEKAN, KANLayer


class _LayerView:
    def __init__(self, layer: KANLayer) -> None:
        self.base = layer.base_weight.detach().numpy()  # [out, in]
        self.coef = layer.spline_weight.detach().numpy()  # [out, in, n_basis]
        self.scale = layer.spline_scale.detach().numpy()  # [out, in]
        self.poly = layer.cell_polynomials.numpy()  # [order + 1, order + 1]
        self.lo, self.hi = layer.grid_range
        self.cells = layer.grid_size
        self.window = np.arange(layer.spline_order + 1)
        self.inputs = np.arange(layer.in_features)[None, :, None]

    def edges(self, x: np.ndarray) -> np.ndarray:
        """phi ``[B, out, in]``: the order+1 non-zero B-splines of each input, times their coefficients."""
        # np.minimum/maximum rather than np.clip: a third of the cost on tiny arrays
        u = (np.minimum(np.maximum(x, self.lo), self.hi) - self.lo) * (self.cells / (self.hi - self.lo))
        cell = np.minimum(np.floor(u), self.cells - 1)
        f = (u - cell)[..., None]
        weights = np.concatenate([np.ones_like(f), f, f * f, f * f * f], -1) @ self.poly  # [B, in, order+1]
        coef = self.coef[:, self.inputs, cell.astype(np.intp)[..., None] + self.window]  # [out, B, in, order+1]
        spline = np.einsum("obim,bim->boi", coef, weights)  # 3x faster than (coef * weights).sum(-1) here
        silu = x / (1.0 + np.exp(-x))
        return silu[:, None, :] * self.base + spline * self.scale


@dataclass
class NumpyTrace:
    q: np.ndarray  # [B, A]
    relevance: np.ndarray  # [B, A, F]


class NumpyPAEKAN:
    """Q-values and LRP-KAN relevances for a batch of states, in NumPy (see the module docstring)."""

    def __init__(self, model: PAEKAN, eps: float = EPSILON) -> None:
        self.model = model
        self.eps = eps
        self.shared, self.heads = _LayerView(model.shared), _LayerView(model.heads)
        self.logits = model.gate.logits.detach().numpy() if model.gate is not None else None
        self.gate_scale = model.gate.scale if model.gate is not None else 1.0

    def __call__(self, states: np.ndarray) -> NumpyTrace:
        x = states
        if self.logits is not None:
            x = x * (self.gate_scale / (1.0 + np.exp(-self.logits)))
        shared = self.shared.edges(x)
        hidden = shared.sum(-1)
        heads = self.heads.edges(hidden)
        value, advantage = heads[:, :1], heads[:, 1:]
        q = value.sum(-1) + advantage.sum(-1) - advantage.sum(-1).mean(-1, keepdims=True)
        hidden_relevance = value + advantage - advantage.mean(1, keepdims=True)  # [B, A, H]
        denominator = hidden + self.eps * np.where(hidden >= 0, 1.0, -1.0)
        relevance = (hidden_relevance / denominator[:, None, :]) @ shared
        return NumpyTrace(q.astype(np.float32, copy=False), relevance.astype(np.float32, copy=False))
