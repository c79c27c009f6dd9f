"""The per-step inference path: PAE-KAN forward pass and LRP-KAN on live views of the torch weights.

At batch 1 or 2 a PAE-KAN forward pass is ~4,200 floating-point operations (a whole AGRL decision, two
passes with LRP for every action and D_a, ~11,600), and torch's per-operator dispatch (~70 operators)
costs many times the arithmetic. So the decision path (Algorithm 1 at every step, in training
and in the decision node) runs outside torch, while training (batch 256, autograd) stays in torch.

Two engines with one interface (``q_values``, ``__call__``): ``NumpyPAEKAN`` here, the reference, and
``agrl_ros.kernel.FusedPAEKAN``, the same maths compiled with numba, which also does a whole decision in
one call. ``make_engine`` picks the compiled one unless ``AGRL_KERNEL=numpy`` is set or it cannot be
loaded (the reason is logged once), and then the NumPy path runs.

The arrays are views of the torch parameters (``Tensor.numpy()`` shares memory), so optimiser steps and
``load_state_dict`` (both in place) are seen without copying. The maths is ``models.KANLayer.edges`` /
``PAEKAN.trace`` and ``attribution.lrp_from_trace``; tests hold the paths equal.
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from agrl_ros.attribution import EPSILON
from agrl_ros.models import PAEKAN, KANLayer

if TYPE_CHECKING:
    from agrl_ros.kernel import FusedPAEKAN

log = logging.getLogger(__name__)
KERNEL_ENV = "AGRL_KERNEL"  # "numpy": the NumPy path even where the compiled kernel loads


class _LayerView:
    def __init__(self, layer: KANLayer) -> None:
        self.base = layer.base_weight.detach().numpy()  # [out, in]
        coef = layer.spline_weight.detach().numpy()  # [out, in, n_basis]
        self.coef = coef.reshape(coef.shape[0], -1)  # [out, in * n_basis], still a view
        self.scale = layer.spline_scale.detach().numpy()  # [out, in]
        self.poly = layer.cell_polynomials.numpy()  # [order + 1, order + 1]
        self.powers = np.arange(layer.spline_order + 1, dtype=np.float32)
        self.cells = layer.grid_size
        lo, hi = layer.grid_range
        self.per_unit = self.cells / (hi - lo)
        self.offset = lo * self.per_unit
        # flat index of input i's first basis function, plus the order+1 consecutive ones that are non-zero
        self.window = (np.arange(layer.in_features) * coef.shape[-1])[None, :, None] + np.arange(layer.spline_order + 1)

    def edges(self, x: np.ndarray) -> np.ndarray:
        """phi ``[B, out, in]``: the order+1 non-zero B-splines of each input, times their coefficients.

        Written for batch 1-2, where each NumPy call costs more than its arithmetic: one call per step where
        there is a choice (np.minimum/maximum rather than np.clip, f ** [0..3], np.take on a flat view,
        einsum rather than (coef * weights).sum(-1)).
        """
        u = np.minimum(np.maximum(x * self.per_unit - self.offset, 0.0), self.cells)  # grid units, clamped
        cell = np.minimum(np.floor(u), self.cells - 1)
        weights = ((u - cell)[..., None] ** self.powers) @ self.poly  # [B, in, order+1]
        coef = np.take(self.coef, cell.astype(np.intp)[..., None] + self.window, axis=1)  # [out, B, in, order+1]
        spline = np.einsum("obim,bim->boi", coef, weights)
        silu = x / (1.0 + np.exp(-x))
        return silu[:, None, :] * self.base + spline * self.scale


@dataclass
class NumpyTrace:
    """What both engines return for a batch: float32, and relevance.sum(-1) + residual = q (float64 sums)."""

    q: np.ndarray  # [B, A]
    relevance: np.ndarray  # [B, A, F]
    residual: np.ndarray  # [B, A]: Q_a − Σ_i R_ai: what the ε stabiliser absorbed (+ Q_a(x₀) under lrp-ref)


class DecisionArrays(NamedTuple):
    """The arrays behind a batch of decisions (``FusedPAEKAN.decision``, ``AttributionGuidedPolicy.attributions``)."""

    q: np.ndarray  # [B, A]
    relevance: np.ndarray  # [B, A, F], at s
    relevance_perturbed: np.ndarray  # [B, A, F], at s̃
    attribution_change: np.ndarray  # [B, A]: D_a, by the policy's metric
    residual: np.ndarray  # [B, A]: Q_a − Σ_i relevance_ai


def residual(q: np.ndarray, relevance: np.ndarray) -> np.ndarray:
    """Q_a − Σ_i R_ai of the float32 values returned, summed in float64 (``attribution.residual``)."""
    return (q.astype(np.float64) - relevance.astype(np.float64).sum(-1)).astype(np.float32)


class NumpyPAEKAN:
    """Q-values and LRP-KAN relevances for a batch of states, in NumPy (see the module docstring)."""

    def __init__(self, model: PAEKAN, eps: float = EPSILON) -> None:
        self.model = model
        self.eps = eps
        self.shared, self.heads = _LayerView(model.shared), _LayerView(model.heads)
        self.logits = model.gate.logits.detach().numpy() if model.gate is not None else None
        self.gate_scale = model.gate.scale if model.gate is not None else 1.0

    def _forward(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Edges of the shared layer, the hidden units, the V and A head edges, and Q ``[B, A]``."""
        x = states
        if self.logits is not None:
            # in the states' precision: float64 states make this a float64 reference (tests compare the kernel with it)
            x = x * (self.gate_scale / (1.0 + np.exp(-self.logits.astype(x.dtype, copy=False))))
        shared = self.shared.edges(x)
        hidden = shared.sum(-1)
        heads = self.heads.edges(hidden)
        value, advantage = heads[:, :1], heads[:, 1:]
        q = value.sum(-1) + advantage.sum(-1) - advantage.sum(-1).mean(-1, keepdims=True)
        return shared, hidden, heads, q

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """Q ``[B, A]`` alone: the forward pass without LRP, for an action that cannot wait for attribution."""
        return self._forward(states)[3].astype(np.float32, copy=False)

    def __call__(self, states: np.ndarray, reference: np.ndarray | None = None) -> NumpyTrace:
        """Q, relevance and residual of every state, by the paper's rule or, with ``reference`` x₀ [F], the
        reference-point rule (every edge, node and head output taken as its difference from x₀'s)."""
        shared, hidden, heads, q = self._forward(states)
        if reference is not None:
            shared_0, hidden_0, heads_0, _ = self._forward(np.asarray(reference, states.dtype).reshape(1, -1))
            shared, hidden, heads = shared - shared_0, hidden - hidden_0, heads - heads_0
        value, advantage = heads[:, :1], heads[:, 1:]
        hidden_relevance = value + advantage - advantage.mean(1, keepdims=True)  # [B, A, H]
        denominator = hidden + self.eps * np.where(hidden >= 0, 1.0, -1.0)
        relevance = ((hidden_relevance / denominator[:, None, :]) @ shared).astype(np.float32, copy=False)
        q = q.astype(np.float32, copy=False)
        return NumpyTrace(q, relevance, residual(q, relevance))


@functools.cache
def fused_engine_class() -> type[FusedPAEKAN] | None:
    """The compiled engine's class, or None where it is switched off or cannot load; decided (and logged)
    once per process. The first call imports ``agrl_ros.kernel``, which loads numba's cached machine code."""
    choice = os.environ.get(KERNEL_ENV, "numba").strip().lower()
    if choice == "numpy":
        log.info("%s=numpy: decisions run on the NumPy path", KERNEL_ENV)
        return None
    if choice not in ("numba", ""):
        log.warning("%s=%r is not 'numba' or 'numpy'; trying the compiled kernel", KERNEL_ENV, choice)
    try:
        from agrl_ros.kernel import FusedPAEKAN
    except Exception as err:  # noqa: BLE001 - whatever stops numba (missing, LLVM, cache), the NumPy path works
        log.warning(
            "fused decision kernel unavailable (%s: %s); decisions run on the NumPy path", type(err).__name__, err
        )
        return None
    return FusedPAEKAN


def make_engine(model: PAEKAN, eps: float = EPSILON) -> NumpyPAEKAN | FusedPAEKAN:
    """The per-step engine for ``model``: the compiled kernel where available, else the NumPy path."""
    fused = fused_engine_class()
    if fused is not None:
        try:
            return fused(model, eps)
        except TypeError as err:  # e.g. a float64 model: the kernel is compiled for float32 weights
            log.warning("fused decision kernel not used for this model (%s); NumPy path", err)
    return NumpyPAEKAN(model, eps)
