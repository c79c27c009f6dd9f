"""The compiled kernel of the fused KAN training step (``agrl_ros.kan_update``): S seeds in one call (numba).

``update_kernel`` reads per seed flat float32 vectors (parameters, target, Adam moments, step counts) laid out
as ``model.parameters()`` in torch's row-major order, at the offsets in ``layout``.

Per seed, one call does what ``Agent.learn`` does in torch (the reference the tests hold it to): the online
net's forward on s, the target net's max over actions at s' (eq. 4; no KAN method uses Double DQN or an
intrinsic bonus), the MSE TD loss (eq. 3), the analytic backward through the dueling head, both KAN layers
and the gate, clipping as ``nn.utils.clip_grad_norm_``, Adam as ``torch.optim.Adam`` and the Polyak update
of the target.

The [B, in, n_basis] basis tensor is never formed. Samples are taken one at a time: an input's four non-zero
cubic B-splines (and their derivatives) are evaluated from its cell offset and spread over that input's
n_basis slots of a per-sample vector (in·n_basis values, in L1), so a layer's forward is two dot products per
output with weff = scale·coef. The backward does not form per-edge gradients per sample either: it adds
d_out_j·basis and d_out_j·SiLU into batch sums, and the gradients of coef (scale·sum), scale (coef·sum) and
base follow once per call, since the spline is linear in its basis. The gate's gradient needs dL/dx per
sample, which is formed only for gated models. All of it is contiguous loops that compile to vector code.

Precision: the long sums over the basis (weff·basis per output, the batch sums of d_out·basis, and
Σ_j d_out_j·weff_j for the gate's dL/dx) run in float32, as torch's do (half the memory traffic and twice the
vector width of float64: ~25 % of the step's time); the rest of the forward and backward in float64 (SiLU's
e^x by ``_exp``, within 2 ulp). The gradient is rounded to float32 as torch's is, and the clip, Adam and the
soft update follow torch's float32 operations in torch's order. What differs from torch is the summation
order of the forward and backward, so results agree to float32 rounding, not bit for bit. Seeds never mix:
the same seed gives the same bits whether it is updated alone or beside others.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import boolean, float32, float64, int64, prange, types, void
from numba.extending import intrinsic

from agrl_ros.kernel import _cache_dir_fallback

_cache_dir_fallback()

_SEEDS = types.ListType(float32[::1])  # one C-contiguous float32 vector per seed
_inline = numba.njit(cache=True, inline="always", error_model="numpy")
# The batch loop may reorder sums and fuse multiply-adds (what lets its dot products and accumulations run as
# vector code); nothing else is relaxed: no NaN / inf assumptions. The clip and Adam keep IEEE order.
_SUM_IN_ANY_ORDER = {"reassoc", "contract"}
N_TENSORS = 7  # gate logits (empty without a gate), then base, coefficients, scale of the shared and head layers


@intrinsic
def _bits_as_float(typingctx, bits):  # noqa: ARG001 (numba's intrinsic signature)
    """The float64 whose bit pattern is the int64 ``bits`` (how 2^k is built without a library call)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@_inline
def _exp(x: float) -> float:
    """e^x within 2 ulp for |x| ≤ 700 (clamped beyond): x = k·ln2 + r, |r| ≤ ln2/2, e^r by its Taylor series to
    r^12 (remainder < 2e-16), times 2^k from the exponent bits. Plain arithmetic, unlike the libm call, so a
    loop of these is vector code."""
    x = min(max(x, -700.0), 700.0)
    k = np.floor(x * 1.4426950408889634 + 0.5)
    r = (x - k * 0.6931471803691238) - k * 1.9082149292705877e-10  # ln2 in two parts: r exact to rounding
    p = 1.0 / 479001600.0  # Horner from 1/12!: the coefficients 1/n! for n = 11 … 0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    return p * _bits_as_float((np.int64(k) + 1023) << 52)


@_inline
def _prologue(x, grid, poly, n_basis, dense, cell, w, dw, silu, dsilu) -> None:
    """Everything per input x_i that a KAN layer's forward and backward read: SiLU and SiLU', the cell, the four
    non-zero cubic B-splines w[k, i] (basis cell + k) and their derivatives dw[k, i] by x_i, as
    ``KANLayer.basis`` computes them (x clamped to the grid range: no gradient outside it, as torch's clamp
    passes none), and the basis spread over ``dense`` (n_basis values per input, one sample at a time)."""
    n = x.size
    lo, hi, per_unit, cells = grid[0], grid[1], grid[2], grid[3]
    for i in range(n):
        xi = x[i]
        sig = 1.0 / (1.0 + _exp(-xi))
        silu[i] = xi * sig
        dsilu[i] = sig * (1.0 + xi * (1.0 - sig))
    # loop invariants in scalars and every output in its own row: stores that might alias them would keep
    # the loop from being vector code
    p00, p10, p20, p30 = poly[0, 0], poly[1, 0], poly[2, 0], poly[3, 0]
    p01, p11, p21, p31 = poly[0, 1], poly[1, 1], poly[2, 1], poly[3, 1]
    p02, p12, p22, p32 = poly[0, 2], poly[1, 2], poly[2, 2], poly[3, 2]
    p03, p13, p23, p33 = poly[0, 3], poly[1, 3], poly[2, 3], poly[3, 3]
    w0, w1, w2, w3, d0, d1, d2, d3 = w[0], w[1], w[2], w[3], dw[0], dw[1], dw[2], dw[3]
    for i in range(n):
        xi = x[i]
        u = (min(max(xi, lo), hi) - lo) * per_unit
        c = min(np.floor(u), cells - 1.0)  # x == hi belongs to the last cell, at f = 1
        f = u - c
        cell[i] = np.int64(c)
        du = per_unit if (xi >= lo) & (xi <= hi) else 0.0
        w0[i] = p00 + f * (p10 + f * (p20 + f * p30))
        w1[i] = p01 + f * (p11 + f * (p21 + f * p31))
        w2[i] = p02 + f * (p12 + f * (p22 + f * p32))
        w3[i] = p03 + f * (p13 + f * (p23 + f * p33))
        d0[i] = du * (p10 + f * (2.0 * p20 + 3.0 * f * p30))
        d1[i] = du * (p11 + f * (2.0 * p21 + 3.0 * f * p31))
        d2[i] = du * (p12 + f * (2.0 * p22 + 3.0 * f * p32))
        d3[i] = du * (p13 + f * (2.0 * p23 + 3.0 * f * p33))
    dense[:] = 0.0
    for i in range(n):
        row = i * n_basis + cell[i]
        dense[row] = w0[i]
        dense[row + 1] = w1[i]
        dense[row + 2] = w2[i]
        dense[row + 3] = w3[i]


@_inline
def _forward(base, weff, silu, dense, out) -> None:
    """out_j = Σ_i base_ji·SiLU(x_i) + Σ_(i,c) scale_ji·coef_jic·B_c(x_i) (``KANLayer.forward``), with
    weff = scale·coef [out, in·n_basis]: two dot products per output."""
    for j in range(out.size):
        bj, wj = base[j], weff[j]
        a = 0.0
        for i in range(silu.size):
            a += bj[i] * silu[i]
        s = np.float32(0.0)
        for k in range(dense.size):
            s += wj[k] * dense[k]
        out[j] = a + np.float64(s)


@_inline
def _backward(d_out, base, weff, silu, dsilu, dense, cell, dw, n_basis, m_base, m_dense, d_in, need_d_in, v, u):
    """Given dL/d out: m_base[j] += d_out_j·SiLU(x) and m_dense[j] += d_out_j·B(x), the batch sums from which
    the gradients of base, coef and scale follow (``_unpack``); and, if asked, d_in = dL/dx:
    SiLU'(x_i)·Σ_j d_out_j·base_ji + Σ_k B'_(cell+k)(x_i)·Σ_j d_out_j·weff_j(i, cell+k)."""
    n_in = silu.size
    for j in range(d_out.size):
        g = d_out[j]
        g32 = np.float32(g)
        mb, md = m_base[j], m_dense[j]
        for i in range(n_in):
            mb[i] += g * silu[i]
        for k in range(dense.size):
            md[k] += g32 * dense[k]
    if need_d_in:
        v[:] = 0.0
        u[:] = 0.0
        for j in range(d_out.size):
            g = d_out[j]
            g32 = np.float32(g)
            bj, wj = base[j], weff[j]
            for k in range(v.size):
                v[k] += g32 * wj[k]
            for i in range(n_in):
                u[i] += g * bj[i]
        for i in range(n_in):
            c = i * n_basis + cell[i]
            slope = v[c] * dw[0, i] + v[c + 1] * dw[1, i] + v[c + 2] * dw[2, i] + v[c + 3] * dw[3, i]
            d_in[i] = u[i] * dsilu[i] + slope


@_inline
def _pack(p, base, coef, scale, n_in, n_out, n_basis, base_out, weff_out) -> None:
    """A layer's base [out, in] (float64) and weff = scale·coef [out, in·n_basis] (float32, the one rounding of
    an exact product) from the flat vector p (torch's row-major tensors at their offsets)."""
    for j in range(n_out):
        for i in range(n_in):
            e = j * n_in + i
            base_out[j, i] = p[base + e]
            s = np.float64(p[scale + e])
            for c in range(n_basis):
                weff_out[j, i * n_basis + c] = s * p[coef + e * n_basis + c]


@_inline
def _unpack(p, base, coef, scale, n_in, n_out, n_basis, m_base, m_dense, grad) -> None:
    """The layer's gradients from the batch sums: d base = m_base, d coef_jic = scale_ji·m_dense_j(i,c),
    d scale_ji = Σ_c coef_jic·m_dense_j(i,c) (the spline value is linear in the basis)."""
    for j in range(n_out):
        for i in range(n_in):
            e = j * n_in + i
            grad[base + e] = m_base[j, i]
            s = np.float64(p[scale + e])
            total = 0.0
            for c in range(n_basis):
                m = m_dense[j, i * n_basis + c]
                grad[coef + e * n_basis + c] = s * m
                total += p[coef + e * n_basis + c] * m
            grad[scale + e] = total


@_inline
def _dueling(out, n_actions) -> float:
    """mean_a A_a of the head's outputs (row 0: V, rows 1…A: A)."""
    mean = 0.0
    for a in range(n_actions):
        mean += out[1 + a]
    return mean / n_actions


@numba.njit(cache=True, error_model="numpy", fastmath=_SUM_IN_ANY_ORDER)
def _gradient(p, tp, obs, action, reward, next_obs, terminated, layout, grid, poly, hyper, grad) -> tuple:
    """The TD loss's gradient (float64, flat like p) for one seed's batch; returns (loss, mean Q(s, a))."""
    n_features, n_hidden, n_out, n_basis, has_gate = layout[0], layout[1], layout[2], layout[3], layout[4] != 0
    bounds = layout[5:]
    b1, c1, s1, b2, c2, s2 = bounds[1], bounds[2], bounds[3], bounds[4], bounds[5], bounds[6]
    n_actions, gamma, gate_scale = n_out - 1, hyper[0], hyper[7]
    g1, g2 = grid[0], grid[1]
    batch = obs.shape[0]
    shared, shared_t = (
        (np.empty((n_hidden, n_features)), np.empty((n_hidden, n_features * n_basis), np.float32)),
        (
            np.empty((n_hidden, n_features)),
            np.empty((n_hidden, n_features * n_basis), np.float32),
        ),
    )
    heads, heads_t = (
        (np.empty((n_out, n_hidden)), np.empty((n_out, n_hidden * n_basis), np.float32)),
        (
            np.empty((n_out, n_hidden)),
            np.empty((n_out, n_hidden * n_basis), np.float32),
        ),
    )
    _pack(p, b1, c1, s1, n_features, n_hidden, n_basis, shared[0], shared[1])
    _pack(tp, b1, c1, s1, n_features, n_hidden, n_basis, shared_t[0], shared_t[1])
    _pack(p, b2, c2, s2, n_hidden, n_out, n_basis, heads[0], heads[1])
    _pack(tp, b2, c2, s2, n_hidden, n_out, n_basis, heads_t[0], heads_t[1])
    m_base1, m_dense1 = np.zeros((n_hidden, n_features)), np.zeros((n_hidden, n_features * n_basis), np.float32)
    m_base2, m_dense2 = np.zeros((n_out, n_hidden)), np.zeros((n_out, n_hidden * n_basis), np.float32)
    gate, gate_slope, target_gate = np.ones(n_features), np.zeros(n_features), np.ones(n_features)
    if has_gate:  # g = λ·σ(z) (eq. 6) and dg/dz, for the online and the target net
        for i in range(n_features):
            sig = 1.0 / (1.0 + np.exp(-np.float64(p[i])))
            gate[i], gate_slope[i] = gate_scale * sig, gate_scale * sig * (1.0 - sig)
            target_gate[i] = gate_scale / (1.0 + np.exp(-np.float64(tp[i])))
    # per-sample scratch: layer 1 (inputs x), layer 2 (inputs: the hidden nodes)
    x, dense1, cell1 = np.empty(n_features), np.empty(n_features * n_basis, np.float32), np.empty(n_features, np.int64)
    w1, dw1, silu1, dsilu1 = (
        np.empty((4, n_features)),
        np.empty((4, n_features)),
        np.empty(n_features),
        np.empty(n_features),
    )
    hidden, d_hidden, dense2, cell2 = (
        np.empty(n_hidden),
        np.empty(n_hidden),
        np.empty(n_hidden * n_basis, np.float32),
        np.empty(n_hidden, np.int64),
    )
    w2, dw2, silu2, dsilu2 = np.empty((4, n_hidden)), np.empty((4, n_hidden)), np.empty(n_hidden), np.empty(n_hidden)
    out, d_out, d_x, gate_grad = np.empty(n_out), np.empty(n_out), np.empty(n_features), np.zeros(n_features)
    v1, u1, v2, u2 = (
        np.empty(n_features * n_basis, np.float32),
        np.empty(n_features),
        np.empty(n_hidden * n_basis, np.float32),
        np.empty(n_hidden),
    )

    loss, q_sum = 0.0, 0.0
    for b in range(batch):
        # the target: max_a Q'(s', a) (eq. 4, not Double), no gradient
        for i in range(n_features):
            x[i] = next_obs[b, i] * target_gate[i]
        _prologue(x, g1, poly, n_basis, dense1, cell1, w1, dw1, silu1, dsilu1)
        _forward(shared_t[0], shared_t[1], silu1, dense1, hidden)
        _prologue(hidden, g2, poly, n_basis, dense2, cell2, w2, dw2, silu2, dsilu2)
        _forward(heads_t[0], heads_t[1], silu2, dense2, out)
        mean = _dueling(out, n_actions)
        q_next = -np.inf
        for a in range(n_actions):
            q_next = max(q_next, out[0] + out[1 + a] - mean)
        y = reward[b] + gamma * (1.0 - terminated[b]) * q_next

        # the online net at (s, a): Q = V + A_a − mean(A) (eq. 2)
        for i in range(n_features):
            x[i] = obs[b, i] * gate[i]
        _prologue(x, g1, poly, n_basis, dense1, cell1, w1, dw1, silu1, dsilu1)
        _forward(shared[0], shared[1], silu1, dense1, hidden)
        _prologue(hidden, g2, poly, n_basis, dense2, cell2, w2, dw2, silu2, dsilu2)
        _forward(heads[0], heads[1], silu2, dense2, out)
        act = action[b]
        q = out[0] + out[1 + act] - _dueling(out, n_actions)
        error = q - y
        loss += error * error
        q_sum += q

        # backward of mean (Q − y)² (eq. 3): dL/dQ = 2(Q − y)/B, then the heads, the shared layer, the gate
        delta = 2.0 * error / batch
        d_out[0] = delta
        for a in range(n_actions):
            d_out[1 + a] = delta * ((1.0 if a == act else 0.0) - 1.0 / n_actions)
        _backward(
            d_out,
            heads[0],
            heads[1],
            silu2,
            dsilu2,
            dense2,
            cell2,
            dw2,
            n_basis,
            m_base2,
            m_dense2,
            d_hidden,
            True,
            v2,
            u2,
        )
        _backward(
            d_hidden,
            shared[0],
            shared[1],
            silu1,
            dsilu1,
            dense1,
            cell1,
            dw1,
            n_basis,
            m_base1,
            m_dense1,
            d_x,
            has_gate,
            v1,
            u1,
        )
        if has_gate:
            for i in range(n_features):
                gate_grad[i] += d_x[i] * obs[b, i] * gate_slope[i]

    _unpack(p, b1, c1, s1, n_features, n_hidden, n_basis, m_base1, m_dense1, grad)
    _unpack(p, b2, c2, s2, n_hidden, n_out, n_basis, m_base2, m_dense2, grad)
    for i in range(bounds[1]):  # the gate's slot: empty without a gate
        grad[i] = gate_grad[i]
    return loss / batch, q_sum / batch


@numba.njit(cache=True, error_model="numpy")
def _seed_update(
    p, tp, m, v, steps, obs, action, reward, next_obs, terminated, layout, grid, poly, hyper, apply, grad32, stats
) -> None:
    """One seed: the gradient, then (with ``apply``) clip_grad_norm_, Adam and the soft update, in torch's float32
    operations and order (``nn.utils.clip_grad_norm_`` and ``optim.adam._multi_tensor_adam``)."""
    grad = np.empty(p.size)
    loss, q_mean = _gradient(p, tp, obs, action, reward, next_obs, terminated, layout, grid, poly, hyper, grad)
    lr, beta1, beta2, eps, tau, max_norm = hyper[1], hyper[2], hyper[3], hyper[4], hyper[5], hyper[6]
    bounds = layout[5:]
    # clip_grad_norm_: the float32 gradient's per-tensor norms, the norm of those, then one scale factor
    total = 0.0
    for t in range(N_TENSORS):
        square = 0.0
        for k in range(bounds[t], bounds[t + 1]):
            g = np.float32(grad[k])
            grad32[k] = g
            square += np.float64(g) * g
        norm = np.float64(np.float32(np.sqrt(square)))
        total += norm * norm
    total_norm = np.float32(np.sqrt(total))
    stats[0], stats[1], stats[2] = loss, q_mean, total_norm
    if not apply:
        return
    # max_norm / (total + 1e-6) is a reciprocal, then a product, in torch (Tensor.__rtruediv__)
    coef = min((np.float32(1.0) / (total_norm + np.float32(1e-6))) * np.float32(max_norm), np.float32(1.0))

    for t in range(N_TENSORS):  # torch keeps one step count per parameter tensor
        steps[t] += np.float32(1.0)
    step = np.float64(steps[0])
    step_size = np.float32(-(lr / (1.0 - beta1**step)))
    bias2_sqrt = np.float32((1.0 - beta2**step) ** 0.5)
    weight1, beta2_32, weight2 = np.float32(1.0 - beta1), np.float32(beta2), np.float32(1.0 - beta2)
    eps32, tau32 = np.float32(eps), np.float32(tau)
    for k in range(p.size):
        g = grad32[k] * coef
        mk = m[k] + weight1 * (g - m[k])  # lerp toward g by 1 − β1
        vk = v[k] * beta2_32 + weight2 * (g * g)
        m[k], v[k] = mk, vk
        pk = p[k] + step_size * (mk / (np.sqrt(vk) / bias2_sqrt + eps32))
        p[k] = pk
        tp[k] = tp[k] + tau32 * (pk - tp[k])  # soft_update: θ' ← θ' + τ(θ − θ'), after the step


@numba.njit(
    void(
        _SEEDS,
        _SEEDS,
        _SEEDS,
        _SEEDS,
        _SEEDS,
        float32[:, :, ::1],
        int64[:, ::1],
        float32[:, ::1],
        float32[:, :, ::1],
        float32[:, ::1],
        int64[::1],
        float64[:, ::1],
        float64[:, ::1],
        float64[::1],
        boolean,
        float32[:, ::1],
        float64[:, ::1],
    ),
    cache=True,
    nogil=True,
    parallel=True,
    error_model="numpy",
)
def update_kernel(
    params,
    targets,
    exp_avgs,
    exp_avg_sqs,
    steps,
    obs,
    action,
    reward,
    next_obs,
    terminated,
    layout,
    grid,
    poly,
    hyper,
    apply,
    grads,
    stats,
):
    """One TD step for every seed s (its batch is obs[s] …): gradients into grads[s] (float32, before
    clipping), loss, mean Q and gradient norm into stats[s]; with ``apply`` also Adam and the soft update."""
    for seed in prange(obs.shape[0]):
        s = np.int64(seed)  # prange counts in unsigned integers; typed lists index by signed ones
        _seed_update(
            params[s],
            targets[s],
            exp_avgs[s],
            exp_avg_sqs[s],
            steps[s],
            obs[s],
            action[s],
            reward[s],
            next_obs[s],
            terminated[s],
            layout,
            grid,
            poly,
            hyper,
            apply,
            grads[s],
            stats[s],
        )
