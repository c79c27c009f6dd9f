"""The fused per-step kernel: one AGRL decision's arithmetic in one compiled call (numba).

A decision is ~11,600 flops (forward at s and s̃, LRP-KAN for every action at both, D_a), on which the NumPy
path (``agrl_ros.inference.NumpyPAEKAN``, the reference the tests compare with) spends nearly all its time in
per-call overhead on tiny arrays. Here the same maths is plain loops, compiled with explicit signatures and
``cache=True``: the first import compiles (tens of seconds) and writes the machine code beside this file
(``__pycache__``); later imports only load it. ``agrl bench decision`` measures both paths. Where the
package is installed read-only numba caches in ``~/.cache/numba`` (or in ``NUMBA_CACHE_DIR``), and where that
cannot be written either, in a per-user temporary directory (``_cache_dir_fallback``). A fresh install
compiles at its first start: run ``python -c "import agrl_ros.kernel"`` once after installing to take that
off the first node start.

Precision: float64 inside (LRP divides by hidden activations, which amplifies rounding), the weights read
as they are (float32 views of the live torch parameters), results stored as float32 like the NumPy path,
with each action's residual Q − Σ relevance computed from the stored values (``attribution``'s contract).
Both attribution rules run here: the paper's, and the reference-point rule against x₀ (``reference``).
The perturbation noise is drawn by the caller's Generator and passed in, so seeded runs draw the same
numbers in the same order whichever path runs; s̃ = clip(s + noise·σ, −1, 1) is formed in float32 with the
operations of ``exploration.perturb``, so it has the same bits.

Importing this module compiles or loads the kernels; ``agrl_ros.inference.make_engine`` imports it lazily
and falls back to the NumPy path if that fails.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
import torch
from numba import float32, float64, int64, void

from agrl_ros.attribution import EPSILON
from agrl_ros.inference import DecisionArrays, NumpyTrace
from agrl_ros.models import PAEKAN, KANLayer

METRIC_CODES = {"euclidean": 0, "cosine": 1, "signflip": 2, "topk": 3}


def _can_write(path: Path) -> bool:
    """Whether ``path`` is a writable directory or could be made one (its nearest existing ancestor is)."""
    while not path.exists():
        path = path.parent
    return path.is_dir() and os.access(path, os.W_OK | os.X_OK)


def _cache_dir_fallback() -> None:
    """Numba caches in ``__pycache__`` beside the source, else in its user-wide directory, and refuses
    ``cache=True`` when neither can be written (a read-only install run by a user without a writable home):
    then the cache goes to a per-user temporary directory instead of failing."""
    if numba.config.CACHE_DIR:
        return
    user_wide = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "numba"
    if _can_write(Path(__file__).resolve().parent / "__pycache__") or _can_write(user_wide):
        return
    numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), f"agrl_ros-numba-{os.getuid()}")


_cache_dir_fallback()

_V, _M, _T = float32[::1], float32[:, ::1], float32[:, :, ::1]  # C-contiguous float32 vector, matrix, tensor


class ModelWeights(NamedTuple):
    """The model as the kernels take it: the gate, then per layer its ``LayerWeights`` fields, flat (numba unboxes
    a namedtuple argument field by field at every call, several times the cost of flat arrays on this per-step
    path). Views of the live torch parameters."""

    gate_logits: np.ndarray  # [F] float32, empty without a gate (KAN-IDRL)
    gate_scale: float  # λ of g = λ·σ(z)
    shared_base: np.ndarray  # shared layer [H, F]
    shared_coef: np.ndarray  # [H, F, n_basis]
    shared_scale: np.ndarray  # [H, F]
    shared_poly: np.ndarray  # [4, 4]
    shared_grid: np.ndarray  # (per_unit, offset, cells) float64
    heads_base: np.ndarray  # heads layer [1 + A, H] (row 0: V, rows 1…A: A)
    heads_coef: np.ndarray
    heads_scale: np.ndarray
    heads_poly: np.ndarray
    heads_grid: np.ndarray


_MODEL = (_V, float64, _M, _T, _M, _M, float64[::1], _M, _T, _M, _M, float64[::1])  # ModelWeights' types


class LayerWeights(NamedTuple):
    """One cubic KAN layer (``KANLayer``), built inside the kernels from ``ModelWeights``' fields."""

    base: np.ndarray  # base weight [out, in]
    coef: np.ndarray  # spline coefficients [out, in, n_basis]
    scale: np.ndarray  # spline scale [out, in]
    poly: np.ndarray  # cubic cell polynomials [4, 4]
    grid: np.ndarray  # per_unit, offset, cells


class Work(NamedTuple):
    """Per-call scratch, float64: one state's forward pass and its LRP."""

    x: np.ndarray  # gated input [F]
    shared_edges: np.ndarray  # phi of the shared layer [H, F]
    hidden: np.ndarray  # its node activations [H]
    head_edges: np.ndarray  # phi of the heads [1 + A, H]
    q: np.ndarray  # [A]
    ratio: np.ndarray  # R_ak / (h_k + ε·sign) [A, H]
    relevance: np.ndarray  # [A, F]


def _compiled(*arg_types: object) -> Callable[[Callable], numba.core.registry.CPUDispatcher]:
    # explicit signatures: compiled (or loaded from the cache) at import, never at a first call
    return numba.njit(void(*arg_types), cache=True, nogil=True, error_model="numpy")


_inline = numba.njit(cache=True, inline="always")


@_inline
def _layer(x: np.ndarray, layer: LayerWeights, phi: np.ndarray) -> None:
    """phi [out, in] of a cubic KAN layer at x [in] (``KANLayer.edges``): the four non-zero B-splines of each
    input (polynomials in its offset inside its cell, held in registers), times their coefficients, plus
    the SiLU branch."""
    base, coef, scale, poly = layer.base, layer.coef, layer.scale, layer.poly
    per_unit, offset, cells = layer.grid[0], layer.grid[1], layer.grid[2]
    n_out, n_in = base.shape
    for i in range(n_in):
        xi = x[i]
        u = min(max(xi * per_unit - offset, 0.0), cells)  # grid units, clamped: the spline holds its end value
        cell = min(np.floor(u), cells - 1.0)  # x == hi belongs to the last cell, at offset 1
        f = u - cell
        c = int(cell)
        w0 = poly[0, 0] + f * (poly[1, 0] + f * (poly[2, 0] + f * poly[3, 0]))
        w1 = poly[0, 1] + f * (poly[1, 1] + f * (poly[2, 1] + f * poly[3, 1]))
        w2 = poly[0, 2] + f * (poly[1, 2] + f * (poly[2, 2] + f * poly[3, 2]))
        w3 = poly[0, 3] + f * (poly[1, 3] + f * (poly[2, 3] + f * poly[3, 3]))
        silu = xi / (1.0 + np.exp(-xi))  # the SiLU branch sees the raw input
        for j in range(n_out):
            spline = coef[j, i, c] * w0 + coef[j, i, c + 1] * w1 + coef[j, i, c + 2] * w2 + coef[j, i, c + 3] * w3
            phi[j, i] = base[j, i] * silu + scale[j, i] * spline


@_inline
def _gate(logits: np.ndarray, gate_scale: float, n_features: int) -> np.ndarray:
    """g = λ·σ(z) (eq. 6), once per call (the same for every state); all ones without a gate (KAN-IDRL).
    Computed outside the per-state loop on purpose: the compiler cannot hoist it past the output stores."""
    gate = np.ones(n_features)
    for i in range(logits.size):
        gate[i] = gate_scale / (1.0 + np.exp(-np.float64(logits[i])))
    return gate


@_inline
def _work(shared: LayerWeights, heads: LayerWeights) -> Work:
    n_hidden, n_features = shared.base.shape
    n_actions = heads.base.shape[0] - 1
    return Work(
        np.empty(n_features),
        np.empty((n_hidden, n_features)),
        np.empty(n_hidden),
        np.empty(heads.base.shape),
        np.empty(n_actions),
        np.empty((n_actions, n_hidden)),
        np.empty((n_actions, n_features)),
    )


@_inline
def _forward(s: np.ndarray, gate: np.ndarray, shared: LayerWeights, heads: LayerWeights, work: Work) -> None:
    """gate → shared KAN → heads (row 0 V, rows 1… A) → Q = V + A − mean(A), keeping phi for LRP."""
    x, q = work.x, work.q
    n_hidden, n_features = work.shared_edges.shape
    for i in range(n_features):
        x[i] = s[i] * gate[i]
    _layer(x, shared, work.shared_edges)
    for k in range(n_hidden):
        work.hidden[k] = work.shared_edges[k].sum()
    _layer(work.hidden, heads, work.head_edges)
    value = work.head_edges[0].sum()
    mean = 0.0
    for a in range(q.size):
        q[a] = work.head_edges[1 + a].sum()
        mean += q[a]
    mean /= q.size
    for a in range(q.size):
        q[a] = value + q[a] - mean


class Baseline(NamedTuple):
    """The trace at the reference x₀ that the reference-point rule takes differences from."""

    shared_edges: np.ndarray  # [H, F]
    hidden: np.ndarray  # [H]
    head_edges: np.ndarray  # [1 + A, H]


@_inline
def _baseline(
    reference: np.ndarray, gate: np.ndarray, shared: LayerWeights, heads: LayerWeights, work: Work
) -> Baseline:
    """The forward pass at x₀, once per call (x₀ is the same for every state). For the paper's rule
    (``reference`` empty), which never reads it, views of ``work`` instead of new arrays."""
    if reference.size == 0:
        return Baseline(work.shared_edges, work.hidden, work.head_edges)
    work = _work(shared, heads)
    _forward(reference, gate, shared, heads, work)
    return Baseline(work.shared_edges, work.hidden, work.head_edges)


@_inline
def _relevance(eps: float, work: Work) -> None:
    """LRP-KAN (eq. 12–13, ``attribution.lrp_from_trace``) into ``work.relevance`` [A, F]: hidden node k's
    relevance for Q_a is phi^V_k + phi^A_ak − mean_j phi^A_jk, handed back to input i as phi_ki / (h_k + ε·sign)."""
    phi1, hidden, phi2, ratio, r = work.shared_edges, work.hidden, work.head_edges, work.ratio, work.relevance
    n_hidden, n_features = phi1.shape
    n_actions = r.shape[0]
    for k in range(n_hidden):
        mean = 0.0
        for a in range(n_actions):
            mean += phi2[1 + a, k]
        mean /= n_actions
        denominator = hidden[k] + eps if hidden[k] >= 0 else hidden[k] - eps
        for a in range(n_actions):
            ratio[a, k] = (phi2[0, k] + phi2[1 + a, k] - mean) / denominator
    r[:] = 0.0
    for a in range(n_actions):  # k outside, i inside: contiguous rows (vectorised), the same order of sums
        for k in range(n_hidden):
            weight = ratio[a, k]
            for i in range(n_features):
                r[a, i] += weight * phi1[k, i]


@_inline
def _less_baseline(work: Work, base: Baseline) -> None:
    """The reference-point rule's trace: every edge and node output of ``work`` less its value at x₀, in place
    (``work.q`` keeps Q(x)). ``_relevance`` of the result is the rule: the dueling combination is linear, so
    Δ(phi^V_k + phi^A_ak − mean_j phi^A_jk) is the same combination of the Δphi."""
    for k in range(work.hidden.size):
        work.hidden[k] -= base.hidden[k]
        for i in range(work.shared_edges.shape[1]):
            work.shared_edges[k, i] -= base.shared_edges[k, i]
        for j in range(work.head_edges.shape[0]):
            work.head_edges[j, k] -= base.head_edges[j, k]


@_inline
def _store(work: Work, q_row: np.ndarray, r_row: np.ndarray, residual_row: np.ndarray) -> None:
    """Q and r as float32, and residual_a = Q_a − Σ_i R_ai of the stored values summed in float64, so that a
    reader's Σ_i R_ai + residual_a equals its Q_a to the rounding of the residual itself."""
    q, r = work.q, work.relevance
    for a in range(q.size):
        q_row[a] = q[a]
        total = 0.0
        for i in range(r.shape[1]):
            r_row[a, i] = r[a, i]
            total += np.float64(r_row[a, i])
        residual_row[a] = np.float64(q_row[a]) - total


@_inline
def _top(v: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest |v|, ties to the lower index: ``np.argsort(-|v|, kind="stable")[:k]``."""
    top = np.full(k, -1, np.int64)
    for t in range(k):
        best, best_i = -1.0, -1
        for i in range(v.size):
            if abs(v[i]) > best and not (top[:t] == i).any():
                best, best_i = abs(v[i]), i
        top[t] = best_i
    return top


@_inline
def _attribution_change(r: np.ndarray, rt: np.ndarray, metric: int, k: int) -> float:
    """One action's D_a from its stored (float32) relevances, as ``exploration.attribution_change``."""
    n = r.size
    if metric == 0:  # euclidean, eq. 21
        total = 0.0
        for i in range(n):
            total += (np.float64(r[i]) - rt[i]) ** 2
        return np.sqrt(total)
    if metric == 1:  # cosine
        dot, rr, tt = 0.0, 0.0, 0.0
        for i in range(n):
            dot += np.float64(r[i]) * rt[i]
            rr += np.float64(r[i]) * r[i]
            tt += np.float64(rt[i]) * rt[i]
        return 1.0 - dot / max(np.sqrt(rr * tt), 1e-12)
    if metric == 2:  # signflip; np.sign(0) = 0 is a sign of its own
        flips = 0
        for i in range(n):
            flips += np.sign(r[i]) != np.sign(rt[i])
        return flips / n
    k = min(k, n)  # topk: the share of the k most relevant features that leave the top-k set
    top, top_tilde = _top(r, k), _top(rt, k)
    kept = 0
    for t in range(k):
        kept += (top_tilde == top[t]).any()
    return 1.0 - kept / k


@_inline
def _explore(
    state: np.ndarray,
    noise: np.ndarray,
    sigma: np.ndarray,
    eps: float,
    metric: int,
    k: int,
    gate: np.ndarray,
    shared: LayerWeights,
    heads: LayerWeights,
    work: Work,
    s_tilde: np.ndarray,
    relevance: np.ndarray,
    relevance_perturbed: np.ndarray,
    attribution_change: np.ndarray,
) -> None:
    """s̃ = clip(s + noise·σ, −1, 1), the paper's relevance at s̃ [A, F], and each action's D_a of ``relevance``
    (the paper's, at s) against it."""
    for i in range(s_tilde.size):  # float32 throughout, as exploration.perturb
        s_tilde[i] = min(max(state[i] + noise[i] * sigma[i], np.float32(-1.0)), np.float32(1.0))
    _forward(s_tilde, gate, shared, heads, work)
    _relevance(eps, work)
    relevance_perturbed[:] = work.relevance
    for a in range(attribution_change.size):
        attribution_change[a] = _attribution_change(relevance[a], relevance_perturbed[a], metric, k)


# The compiled entry points take ``ModelWeights``' fields flat (see there) and name the layers again.
@_compiled(_M, *_MODEL, _M)
def q_kernel(
    states: np.ndarray,
    gate_logits: np.ndarray,
    gate_scale: float,
    shared_base: np.ndarray,
    shared_coef: np.ndarray,
    shared_scale: np.ndarray,
    shared_poly: np.ndarray,
    shared_grid: np.ndarray,
    heads_base: np.ndarray,
    heads_coef: np.ndarray,
    heads_scale: np.ndarray,
    heads_poly: np.ndarray,
    heads_grid: np.ndarray,
    q_out: np.ndarray,
) -> None:
    """Q ``[B, A]`` alone (the early maneuver on a greedy step)."""
    shared = LayerWeights(shared_base, shared_coef, shared_scale, shared_poly, shared_grid)
    heads = LayerWeights(heads_base, heads_coef, heads_scale, heads_poly, heads_grid)
    gate, work = _gate(gate_logits, gate_scale, shared_base.shape[1]), _work(shared, heads)
    for b in range(states.shape[0]):
        _forward(states[b], gate, shared, heads, work)
        q_out[b] = work.q


@_compiled(_M, *_MODEL, float64, _V, _M, _T, _M)
def attribute_kernel(
    states: np.ndarray,
    gate_logits: np.ndarray,
    gate_scale: float,
    shared_base: np.ndarray,
    shared_coef: np.ndarray,
    shared_scale: np.ndarray,
    shared_poly: np.ndarray,
    shared_grid: np.ndarray,
    heads_base: np.ndarray,
    heads_coef: np.ndarray,
    heads_scale: np.ndarray,
    heads_poly: np.ndarray,
    heads_grid: np.ndarray,
    eps: float,
    reference: np.ndarray,
    q_out: np.ndarray,
    relevance_out: np.ndarray,
    residual_out: np.ndarray,
) -> None:
    """Q ``[B, A]``, LRP-KAN relevance ``[B, A, F]`` and residual ``[B, A]`` of every state (batch mode), by the
    paper's rule (``reference`` empty) or against the reference state x₀ [F]."""
    shared = LayerWeights(shared_base, shared_coef, shared_scale, shared_poly, shared_grid)
    heads = LayerWeights(heads_base, heads_coef, heads_scale, heads_poly, heads_grid)
    gate, work = _gate(gate_logits, gate_scale, shared_base.shape[1]), _work(shared, heads)
    if reference.size == 0:  # two loops, not a branch in one: the paper's loop stays as tight as without x₀
        for b in range(states.shape[0]):
            _forward(states[b], gate, shared, heads, work)
            _relevance(eps, work)
            _store(work, q_out[b], relevance_out[b], residual_out[b])
        return
    base = _baseline(reference, gate, shared, heads, work)
    for b in range(states.shape[0]):
        _forward(states[b], gate, shared, heads, work)
        _less_baseline(work, base)
        _relevance(eps, work)
        _store(work, q_out[b], relevance_out[b], residual_out[b])


@_compiled(_M, _M, _V, int64, int64, *_MODEL, float64, _V, _M, _T, _T, _M, _M)
def decision_kernel(
    states: np.ndarray,
    noise: np.ndarray,
    sigma: np.ndarray,
    metric: int,
    k: int,
    gate_logits: np.ndarray,
    gate_scale: float,
    shared_base: np.ndarray,
    shared_coef: np.ndarray,
    shared_scale: np.ndarray,
    shared_poly: np.ndarray,
    shared_grid: np.ndarray,
    heads_base: np.ndarray,
    heads_coef: np.ndarray,
    heads_scale: np.ndarray,
    heads_poly: np.ndarray,
    heads_grid: np.ndarray,
    eps: float,
    reference: np.ndarray,
    q_out: np.ndarray,
    relevance_out: np.ndarray,
    relevance_perturbed_out: np.ndarray,
    attribution_change_out: np.ndarray,
    residual_out: np.ndarray,
) -> None:
    """Everything of one decision per state: Q, r and the residual at s, s̃ = clip(s + noise·σ, −1, 1), r at
    s̃, D_a. D_a always compares the paper's rule at s and s̃; with a ``reference`` x₀ [F] the relevance and
    residual returned for s are the reference-point rule's (from the same forward pass)."""
    shared = LayerWeights(shared_base, shared_coef, shared_scale, shared_poly, shared_grid)
    heads = LayerWeights(heads_base, heads_coef, heads_scale, heads_poly, heads_grid)
    gate, work = _gate(gate_logits, gate_scale, shared_base.shape[1]), _work(shared, heads)
    s_tilde = np.empty(states.shape[1], np.float32)
    if reference.size == 0:  # two loops, not a branch in one: the paper's loop stays as tight as without x₀
        for b in range(states.shape[0]):
            _forward(states[b], gate, shared, heads, work)
            _relevance(eps, work)
            _store(work, q_out[b], relevance_out[b], residual_out[b])
            _explore(
                states[b],
                noise[b],
                sigma,
                eps,
                metric,
                k,
                gate,
                shared,
                heads,
                work,
                s_tilde,
                relevance_out[b],
                relevance_perturbed_out[b],
                attribution_change_out[b],
            )
        return
    base = _baseline(reference, gate, shared, heads, work)
    paper_relevance = np.empty(relevance_out.shape[1:], np.float32)  # r(s) by the paper's rule: D_a's
    for b in range(states.shape[0]):
        _forward(states[b], gate, shared, heads, work)
        _relevance(eps, work)
        paper_relevance[:] = work.relevance
        _less_baseline(work, base)
        _relevance(eps, work)
        _store(work, q_out[b], relevance_out[b], residual_out[b])
        _explore(
            states[b],
            noise[b],
            sigma,
            eps,
            metric,
            k,
            gate,
            shared,
            heads,
            work,
            s_tilde,
            paper_relevance,
            relevance_perturbed_out[b],
            attribution_change_out[b],
        )


def _layer_args(layer: KANLayer) -> tuple[np.ndarray, ...]:
    """Views of the layer's live parameters (``Tensor.numpy()`` shares memory) and its fixed grid."""
    lo, hi = layer.grid_range
    per_unit = layer.grid_size / (hi - lo)
    return (
        layer.base_weight.detach().numpy(),
        layer.spline_weight.detach().numpy(),
        layer.spline_scale.detach().numpy(),
        np.ascontiguousarray(layer.cell_polynomials.numpy(), np.float32),  # a constant (solve leaves it F-ordered)
        np.array([per_unit, lo * per_unit, layer.grid_size], dtype=np.float64),
    )


NO_REFERENCE = np.empty(0, np.float32)  # the kernels' "paper's rule"


class FusedPAEKAN:
    """The NumPy path's interface (``q_values``, ``__call__``) on the compiled kernels, plus ``decision``:
    Q, r(s), r(s̃) and D_a in one call. Reads the live torch weights through views, like the NumPy path.
    ``reference``: None for the paper's LRP-KAN, or x₀ [F] for the reference-point rule (``attribution``)."""

    def __init__(self, model: PAEKAN, eps: float = EPSILON) -> None:
        if any(p.dtype != torch.float32 or not p.is_contiguous() for p in model.parameters()):
            raise TypeError("the fused kernel is compiled for contiguous float32 parameters")
        if model.shared.spline_order != 3 or model.heads.spline_order != 3:
            raise TypeError("the fused kernel evaluates cubic B-splines only (as KANLayer.basis does)")
        self.model, self.eps = model, float(eps)
        logits = model.gate.logits.detach().numpy() if model.gate is not None else np.empty(0, np.float32)
        gate_scale = float(model.gate.scale) if model.gate is not None else 1.0
        self.weights = ModelWeights(logits, gate_scale, *_layer_args(model.shared), *_layer_args(model.heads))
        self.n_features, self.n_actions = model.n_features, model.n_actions
        self._checked_reference: np.ndarray | None = None

    def _states(self, states: np.ndarray) -> np.ndarray:
        states = np.ascontiguousarray(states, dtype=np.float32)
        if states.ndim != 2 or states.shape[1] != self.n_features:
            raise ValueError(f"states must be [B, {self.n_features}], got {states.shape}")
        return states

    def _reference(self, reference: np.ndarray) -> np.ndarray:
        """``reference`` checked (not None: callers pass ``NO_REFERENCE`` for the paper's rule themselves)."""
        if reference is self._checked_reference:  # the policy passes the same x₀ at every step
            return reference
        reference = np.ascontiguousarray(reference, dtype=np.float32)
        if reference.shape != (self.n_features,):
            raise ValueError(f"reference must be [{self.n_features}], got {reference.shape}")
        self._checked_reference = reference
        return reference

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """Q ``[B, A]`` (float32)."""
        states = self._states(states)
        q = np.empty((states.shape[0], self.n_actions), np.float32)
        q_kernel(states, *self.weights, q)
        return q

    def __call__(self, states: np.ndarray, reference: np.ndarray | None = None) -> NumpyTrace:
        """Q ``[B, A]``, relevance ``[B, A, F]`` and residual ``[B, A]`` of every state: also the batch mode for
        recorded runs."""
        states = self._states(states)
        batch, n_actions, n_features = states.shape[0], self.n_actions, self.n_features
        q, residual = np.empty((batch, n_actions), np.float32), np.empty((batch, n_actions), np.float32)
        relevance = np.empty((batch, n_actions, n_features), np.float32)
        reference = NO_REFERENCE if reference is None else self._reference(reference)
        attribute_kernel(states, *self.weights, self.eps, reference, q, relevance, residual)
        return NumpyTrace(q, relevance, residual)

    def decision(
        self,
        states: np.ndarray,
        noise: np.ndarray,
        sigma: np.ndarray,
        metric: str = "euclidean",
        k: int = 5,
        reference: np.ndarray | None = None,
    ) -> DecisionArrays:
        """For states ``[B, F]`` and standard-normal noise ``[B, F]``: Q ``[B, A]``, r(s) and r(s̃)
        ``[B, A, F]``, D ``[B, A]`` by ``metric`` and the residual at s ``[B, A]``, with
        s̃ = clip(s + noise·σ, −1, 1). r(s̃) and D are always the paper's rule (exploration's); r(s) and the
        residual are ``reference``'s rule. Fresh arrays each call (a Decision keeps them)."""
        states = self._states(states)
        noise, sigma = np.ascontiguousarray(noise, np.float32), np.ascontiguousarray(sigma, np.float32)
        if noise.shape != states.shape or sigma.shape != (self.n_features,):
            raise ValueError(f"noise {noise.shape} and sigma {sigma.shape} do not fit states {states.shape}")
        batch, n_actions, n_features = states.shape[0], self.n_actions, self.n_features
        # tuple.__new__: the named tuple without its Python-level __new__, on the per-step path
        out = tuple.__new__(
            DecisionArrays,
            (
                np.empty((batch, n_actions), np.float32),
                np.empty((batch, n_actions, n_features), np.float32),
                np.empty((batch, n_actions, n_features), np.float32),
                np.empty((batch, n_actions), np.float32),
                np.empty((batch, n_actions), np.float32),
            ),
        )
        reference = NO_REFERENCE if reference is None else self._reference(reference)
        decision_kernel(states, noise, sigma, METRIC_CODES[metric], k, *self.weights, self.eps, reference, *out)
        return out
