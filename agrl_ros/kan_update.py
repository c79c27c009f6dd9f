"""A fused KAN training step: S independent PAE-KAN / KAN-IDRL learners updated in one compiled call (numba).

Per seed, one call does what ``Agent.learn`` does in torch (the reference the tests hold it to): the online
net's forward on s, the target net's max over actions at s' (eq. 4; no KAN method uses Double DQN or an
intrinsic bonus), the MSE TD loss (eq. 3), the analytic backward through the dueling head, both KAN layers
and the gate, clipping as ``nn.utils.clip_grad_norm_``, Adam as ``torch.optim.Adam`` and the Polyak update
of the target. The B-spline basis is never stored for the batch: each input's four non-zero cubic bases
and their derivatives are computed in the loop that uses them, one sample at a time, so everything a
sample touches stays in registers and L1.

Precision: the forward and backward run in float64 (the weights read as float32), the gradient is rounded
to float32 as torch's is, and the clip, Adam and the soft update follow torch's float32 operations in
torch's order. What differs from torch is only the summation order (and width) of the forward and
backward, so results agree to float32 rounding, not bit for bit. Seeds never mix: the same seed gives the
same bits whether it is updated alone or beside others.

Memory: per seed, the parameters, the target's parameters and both Adam moments are one float32 vector
each, in the order of ``model.parameters()``, and the torch modules are given views of them (parameter
``.data``, the optimiser's ``exp_avg`` / ``exp_avg_sq`` / ``step``): torch and the kernel share one copy.
So ``Agent.save``, ``Agent.learn``, the decision kernel and checkpoints see every fused step as it lands,
with nothing to copy back. One seed's vectors are separate allocations, so a seed's checkpoint holds only
its own tensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
import torch
from numba import boolean, float32, float64, int64, prange, types, void

from agrl_ros.agents import Agent
from agrl_ros.inference import make_engine
from agrl_ros.kernel import _cache_dir_fallback
from agrl_ros.models import PAEKAN

_cache_dir_fallback()

_SEEDS = types.ListType(float32[::1])  # one C-contiguous float32 vector per seed
_inline = numba.njit(cache=True, inline="always", error_model="numpy")
_N_TENSORS = 7  # gate logits (empty without a gate), then base, coefficients, scale of the shared and head layers


@_inline
def _basis(x: float, grid: np.ndarray, poly: np.ndarray, w: np.ndarray, dw: np.ndarray) -> int:
    """The cell of x and its four non-zero cubic B-splines w[k] (basis cell + k) with their derivatives dw[k]
    by x, as ``KANLayer.basis`` computes them: x clamped to the grid range (no gradient outside it, as
    torch's clamp passes none), the offset f inside the cell, the cell polynomials at f."""
    lo, hi, per_unit, cells = grid[0], grid[1], grid[2], grid[3]
    u = (min(max(x, lo), hi) - lo) * per_unit
    cell = min(np.floor(u), cells - 1.0)  # x == hi belongs to the last cell, at f = 1
    f = u - cell
    du = per_unit if lo <= x <= hi else 0.0
    for k in range(4):
        w[k] = poly[0, k] + f * (poly[1, k] + f * (poly[2, k] + f * poly[3, k]))
        dw[k] = du * (poly[1, k] + f * (2.0 * poly[2, k] + 3.0 * f * poly[3, k]))
    return int(cell)


@_inline
def _layer_forward(
    x: np.ndarray,
    p: np.ndarray,
    base: int,
    coef: int,
    scale: int,
    n_basis: int,
    grid: np.ndarray,
    poly: np.ndarray,
    cell: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    silu: np.ndarray,
    dsilu: np.ndarray,
    spline: np.ndarray,
    out: np.ndarray,
) -> None:
    """out[j] = Σ_i base_ji·SiLU(x_i) + scale_ji·Σ_k coef_ji(cell_i + k)·w_ik (``KANLayer.forward``), keeping
    per input its cell, bases, SiLU and SiLU' and per edge the spline value for the backward pass. The
    parameters are read from the flat vector p at the tensors' offsets (torch's row-major layout)."""
    n_out, n_in = spline.shape
    out[:] = 0.0
    for i in range(n_in):
        xi = x[i]
        c = _basis(xi, grid, poly, w[i], dw[i])
        cell[i] = c
        sig = 1.0 / (1.0 + np.exp(-xi))
        silu[i] = xi * sig
        dsilu[i] = sig * (1.0 + xi * (1.0 - sig))
        for j in range(n_out):
            e = j * n_in + i
            k = coef + e * n_basis + c
            s = p[k] * w[i, 0] + p[k + 1] * w[i, 1] + p[k + 2] * w[i, 2] + p[k + 3] * w[i, 3]
            spline[j, i] = s
            out[j] += p[base + e] * silu[i] + p[scale + e] * s


@_inline
def _layer_backward(
    d_out: np.ndarray,
    p: np.ndarray,
    base: int,
    coef: int,
    scale: int,
    n_basis: int,
    cell: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    silu: np.ndarray,
    dsilu: np.ndarray,
    spline: np.ndarray,
    grad: np.ndarray,
    d_in: np.ndarray,
    need_d_in: bool,
) -> None:
    """Given dL/d out, add dL/d(base, coef, scale) into grad (float64, flat like p) and, if asked, set d_in to
    dL/d x: Σ_j d_out_j·(base_ji·SiLU'(x_i) + scale_ji·Σ_k coef_ji(cell_i + k)·w'_ik)."""
    n_out, n_in = spline.shape
    for i in range(n_in):
        c = cell[i]
        d = 0.0
        for j in range(n_out):
            e = j * n_in + i
            g = d_out[j]
            grad[base + e] += g * silu[i]
            grad[scale + e] += g * spline[j, i]
            t = g * p[scale + e]
            k = coef + e * n_basis + c
            grad[k] += t * w[i, 0]
            grad[k + 1] += t * w[i, 1]
            grad[k + 2] += t * w[i, 2]
            grad[k + 3] += t * w[i, 3]
            if need_d_in:
                slope = p[k] * dw[i, 0] + p[k + 1] * dw[i, 1] + p[k + 2] * dw[i, 2] + p[k + 3] * dw[i, 3]
                d += g * p[base + e] * dsilu[i] + t * slope
        d_in[i] = d


@_inline
def _gate(p: np.ndarray, has_gate: bool, gate_scale: float, n_features: int, gate: np.ndarray, slope: np.ndarray):
    """g = λ·σ(z) (eq. 6) and dg/dz; g = 1 without a gate (KAN-IDRL)."""
    for i in range(n_features):
        if has_gate:
            sig = 1.0 / (1.0 + np.exp(-np.float64(p[i])))
            gate[i] = gate_scale * sig
            slope[i] = gate_scale * sig * (1.0 - sig)
        else:
            gate[i], slope[i] = 1.0, 0.0


@numba.njit(cache=True, error_model="numpy")
def _seed_update(
    p: np.ndarray,
    tp: np.ndarray,
    m: np.ndarray,
    v: np.ndarray,
    steps: np.ndarray,
    obs: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    next_obs: np.ndarray,
    terminated: np.ndarray,
    layout: np.ndarray,
    grid: np.ndarray,
    poly: np.ndarray,
    hyper: np.ndarray,
    apply: bool,
    grad32: np.ndarray,
    stats: np.ndarray,
) -> None:
    n_features, n_hidden, n_out, n_basis, has_gate = layout[0], layout[1], layout[2], layout[3], layout[4] != 0
    bounds = layout[5 : 5 + _N_TENSORS + 1]  # tensor starts in the flat vector, then its length
    b1, c1, s1, b2, c2, s2 = bounds[1], bounds[2], bounds[3], bounds[4], bounds[5], bounds[6]
    n_actions = n_out - 1
    gamma, lr, beta1, beta2, eps, tau, max_norm, gate_scale = (
        hyper[0],
        hyper[1],
        hyper[2],
        hyper[3],
        hyper[4],
        hyper[5],
        hyper[6],
        hyper[7],
    )
    g1, g2 = grid[0], grid[1]
    batch = obs.shape[0]

    gate, gate_slope = np.empty(n_features), np.empty(n_features)
    target_gate, unused = np.empty(n_features), np.empty(n_features)
    _gate(p, has_gate, gate_scale, n_features, gate, gate_slope)
    _gate(tp, has_gate, gate_scale, n_features, target_gate, unused)
    x, hidden, out, d_out, d_hidden, d_x = (
        np.empty(n_features),
        np.empty(n_hidden),
        np.empty(n_out),
        np.empty(n_out),
        np.empty(n_hidden),
        np.empty(n_features),
    )
    cell1, w1, dw1 = np.empty(n_features, np.int64), np.empty((n_features, 4)), np.empty((n_features, 4))
    silu1, dsilu1, spline1 = np.empty(n_features), np.empty(n_features), np.empty((n_hidden, n_features))
    cell2, w2, dw2 = np.empty(n_hidden, np.int64), np.empty((n_hidden, 4)), np.empty((n_hidden, 4))
    silu2, dsilu2, spline2 = np.empty(n_hidden), np.empty(n_hidden), np.empty((n_out, n_hidden))
    grad = np.zeros(p.size)

    loss, q_sum = 0.0, 0.0
    for b in range(batch):
        # the target: max_a Q'(s', a), no gradient (the target's own gate, layers and scratch-free pass)
        for i in range(n_features):
            x[i] = next_obs[b, i] * target_gate[i]
        _layer_forward(x, tp, b1, c1, s1, n_basis, g1, poly, cell1, w1, dw1, silu1, dsilu1, spline1, hidden)
        _layer_forward(hidden, tp, b2, c2, s2, n_basis, g2, poly, cell2, w2, dw2, silu2, dsilu2, spline2, out)
        mean = out[1:].sum() / n_actions
        q_next = -np.inf
        for a in range(n_actions):
            q_next = max(q_next, out[0] + out[1 + a] - mean)
        y = reward[b] + gamma * (1.0 - terminated[b]) * q_next

        # the online net at (s, a)
        for i in range(n_features):
            x[i] = obs[b, i] * gate[i]
        _layer_forward(x, p, b1, c1, s1, n_basis, g1, poly, cell1, w1, dw1, silu1, dsilu1, spline1, hidden)
        _layer_forward(hidden, p, b2, c2, s2, n_basis, g2, poly, cell2, w2, dw2, silu2, dsilu2, spline2, out)
        act = action[b]
        q = out[0] + out[1 + act] - out[1:].sum() / n_actions
        error = q - y
        loss += error * error
        q_sum += q

        # backward: dL/dQ = 2(Q − y)/B; Q = V + A_a − mean(A)
        delta = 2.0 * error / batch
        d_out[0] = delta
        for a in range(n_actions):
            d_out[1 + a] = delta * ((1.0 if a == act else 0.0) - 1.0 / n_actions)
        _layer_backward(d_out, p, b2, c2, s2, n_basis, cell2, w2, dw2, silu2, dsilu2, spline2, grad, d_hidden, True)
        _layer_backward(d_hidden, p, b1, c1, s1, n_basis, cell1, w1, dw1, silu1, dsilu1, spline1, grad, d_x, has_gate)
        if has_gate:
            for i in range(n_features):
                grad[i] += d_x[i] * obs[b, i] * gate_slope[i]

    # clip_grad_norm_: per-tensor norms of the float32 gradient, the norm of those, then one scale factor
    total = 0.0
    for t in range(_N_TENSORS):
        square = 0.0
        for k in range(bounds[t], bounds[t + 1]):
            g = np.float32(grad[k])
            grad32[k] = g
            square += np.float64(g) * g
        norm = np.float64(np.float32(np.sqrt(square)))
        total += norm * norm
    total_norm = np.float32(np.sqrt(total))
    stats[0], stats[1], stats[2] = loss / batch, q_sum / batch, total_norm
    if not apply:
        return
    # max_norm / (total + 1e-6) is a reciprocal then a product in torch (Tensor.__rtruediv__)
    coef = min((np.float32(1.0) / (total_norm + np.float32(1e-6))) * np.float32(max_norm), np.float32(1.0))

    # Adam (torch.optim.Adam, foreach, no weight decay): the float32 operations of _multi_tensor_adam
    for t in range(_N_TENSORS):
        steps[t] += np.float32(1.0)
    step = np.float64(steps[0])
    step_size = np.float32(-(lr / (1.0 - beta1**step)))
    bias2_sqrt = np.float32((1.0 - beta2**step) ** 0.5)
    weight1, beta2_32, weight2 = np.float32(1.0 - beta1), np.float32(beta2), np.float32(1.0 - beta2)
    eps32, tau32 = np.float32(eps), np.float32(tau)
    for k in range(p.size):
        g = grad32[k] * coef
        mk = m[k] + weight1 * (g - m[k])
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
    for s in prange(obs.shape[0]):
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


def _grid(layer: Any) -> np.ndarray:
    lo, hi = layer.grid_range
    return np.array([lo, hi, layer.grid_size / (hi - lo), layer.grid_size], dtype=np.float64)


def _check_same(agents: Sequence[Agent]) -> None:
    """The kernel is compiled for one architecture and one set of update settings: every seed must share them."""
    first = agents[0]
    for agent in agents:
        model = agent.model
        if not isinstance(model, PAEKAN):
            raise TypeError(f"the fused KAN update needs PAE-KAN / KAN-IDRL models, not {type(model).__name__}")
        if model.config != first.model.config:
            raise ValueError(f"seed {agent.seed}: model {model.config} differs from {first.model.config}")
        if model.shared.spline_order != 3 or model.heads.spline_order != 3:
            raise TypeError("the fused KAN update evaluates cubic B-splines only (as KANLayer.basis does)")
        if agent.spec.double or agent.intrinsic is not None:
            raise ValueError(f"method {agent.method!r}: the fused KAN update has no Double DQN or intrinsic bonus")
        for name in ("gamma", "tau", "lr", "grad_clip"):
            if getattr(agent.config, name) != getattr(first.config, name):
                raise ValueError(f"seed {agent.seed}: {name} differs from the first seed's")
        groups = agent.optimizer.param_groups
        if not isinstance(agent.optimizer, torch.optim.Adam) or len(groups) != 1:
            raise TypeError("the fused KAN update replaces a torch.optim.Adam with one parameter group")
        group = groups[0]
        settings = {k: group[k] for k in ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize")}
        first_group = first.optimizer.param_groups[0]
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ValueError(f"Adam settings {settings}: the fused update has no weight decay, AMSGrad or maximize")
        if any(group[k] != first_group[k] for k in settings):
            raise ValueError(f"seed {agent.seed}: Adam settings {settings} differ from the first seed's")
        if [id(q) for q in group["params"]] != [id(q) for q in model.parameters()]:
            raise ValueError("the optimiser must hold exactly the model's parameters, in their order")
        if any(q.dtype != torch.float32 for q in model.parameters()):
            raise TypeError("the fused KAN update is compiled for float32 parameters")


class FusedKANUpdate:
    """S agents' TD updates in one compiled call; the agents' torch modules and Adam state become views of the
    per-seed vectors this object owns (see the module docstring), so they stay usable and current.

    Built from agents of one method family (PAE-KAN or KAN-IDRL, same architecture and update settings). A
    caller that replaces an agent's optimiser state (``optimizer.load_state_dict``) breaks the sharing:
    build a new FusedKANUpdate after that (``Agent.load`` builds fresh agents, so resuming is that case).
    """

    def __init__(self, agents: Sequence[Agent]) -> None:
        agents = list(agents)
        if not agents:
            raise ValueError("the fused KAN update needs at least one agent")
        _check_same(agents)
        self.agents = agents
        model = agents[0].model
        named = list(model.named_parameters())
        self.names = [name for name, _ in named]
        self.shapes = [tuple(q.shape) for _, q in named]
        sizes = [q.numel() for _, q in named]
        if model.gate is None:  # the gate's slot in the layout is empty
            sizes, self._slots = [0, *sizes], list(range(1, _N_TENSORS))
        else:
            self._slots = list(range(_N_TENSORS))
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.n_params = int(bounds[-1])
        self._bounds = bounds
        config = model.config
        self._layout = np.array(
            [
                config["n_features"],
                config["hidden"],
                1 + config["n_actions"],
                model.shared.n_basis,
                model.gate is not None,
            ]
            + bounds.tolist(),
            dtype=np.int64,
        )
        self._grid = np.stack([_grid(model.shared), _grid(model.heads)])
        self._poly = model.shared.cell_polynomials.double().numpy().copy()
        cfg, group = agents[0].config, agents[0].optimizer.param_groups[0]
        gate_scale = float(model.gate.scale) if model.gate is not None else 1.0
        beta1, beta2 = group["betas"]
        self._hyper = np.array(
            [cfg.gamma, group["lr"], beta1, beta2, group["eps"], cfg.tau, cfg.grad_clip, gate_scale], dtype=np.float64
        )
        self._vectors = {key: numba.typed.List.empty_list(float32[::1]) for key in ("p", "t", "m", "v", "step")}
        for agent in agents:
            self._adopt(agent)
        self._grads = np.zeros((len(agents), self.n_params), np.float32)
        self._stats = np.zeros((len(agents), 3), np.float64)

    @property
    def n_seeds(self) -> int:
        return len(self.agents)

    def _views(self, vector: np.ndarray) -> list[torch.Tensor]:
        """Torch views of one seed's vector, one per parameter tensor in model.parameters() order."""
        base = torch.from_numpy(vector)
        return [
            base[self._bounds[slot] : self._bounds[slot + 1]].view(shape)
            for slot, shape in zip(self._slots, self.shapes, strict=True)
        ]

    def _adopt(self, agent: Agent) -> None:
        """Copy the agent's parameters, target and Adam state into new vectors, then point torch at them."""
        params, targets = list(agent.model.parameters()), list(agent.target.parameters())
        vectors = {key: np.zeros(self.n_params, np.float32) for key in ("p", "t", "m", "v")}
        steps = np.zeros(_N_TENSORS, np.float32)  # one per slot: torch keeps a step tensor per parameter
        states = [agent.optimizer.state.get(q) for q in params]
        if len({float(state["step"]) if state else 0.0 for state in states}) != 1:
            raise ValueError(f"seed {agent.seed}: Adam's parameters have taken different numbers of steps")
        views = {key: self._views(vector) for key, vector in vectors.items()}
        for k, (param, target, state) in enumerate(zip(params, targets, states, strict=True)):
            views["p"][k].copy_(param.detach())
            views["t"][k].copy_(target.detach())
            if state:
                views["m"][k].copy_(state["exp_avg"])
                views["v"][k].copy_(state["exp_avg_sq"])
                steps[:] = float(state["step"])
        step_views = torch.from_numpy(steps)
        for k, (param, target) in enumerate(zip(params, targets, strict=True)):
            param.data, target.data = views["p"][k], views["t"][k]
            agent.optimizer.state[param] = {
                "step": step_views[self._slots[k]],
                "exp_avg": views["m"][k],
                "exp_avg_sq": views["v"][k],
            }
        if agent.policy.engine is not None:  # the decision engine held views of the old parameter storage
            agent.policy.engine = make_engine(agent.model)
        for key, vector in vectors.items():
            self._vectors[key].append(vector)
        self._vectors["step"].append(steps)

    def _stack(self, batches: Any) -> tuple[np.ndarray, ...]:
        """obs [S, B, F], action [S, B], reward [S, B], next_obs [S, B, F], terminated [S, B] as the kernel's
        arrays, from one object with those stacked fields or a sequence of S ``replay.Batch``."""
        fields = ("obs", "action", "reward", "next_obs", "terminated")
        if isinstance(batches, Sequence):
            if len(batches) != self.n_seeds:
                raise ValueError(f"{len(batches)} batches for {self.n_seeds} seeds")
            arrays = [np.stack([np.asarray(getattr(b, name)) for b in batches]) for name in fields]
        else:
            arrays = [np.asarray(getattr(batches, name)) for name in fields]
        dtypes = (np.float32, np.int64, np.float32, np.float32, np.float32)
        obs, action, reward, next_obs, terminated = (
            np.ascontiguousarray(a, dtype=d) for a, d in zip(arrays, dtypes, strict=True)
        )
        n_seeds, batch = action.shape
        n_features = int(self._layout[0])
        if n_seeds != self.n_seeds or obs.shape != (n_seeds, batch, n_features) or next_obs.shape != obs.shape:
            raise ValueError(f"batch of obs {obs.shape}, action {action.shape}: expected [{self.n_seeds}, B, ...]")
        if reward.shape != action.shape or terminated.shape != action.shape:
            raise ValueError(f"reward {reward.shape} and terminated {terminated.shape} must be {action.shape}")
        if batch == 0:
            raise ValueError("an update needs a non-empty batch")
        n_actions = int(self._layout[2]) - 1
        if action.min() < 0 or action.max() >= n_actions:
            raise ValueError(f"actions must lie in [0, {n_actions})")
        return obs, action, reward, next_obs, terminated

    def _run(self, batches: Any, apply: bool) -> list[dict[str, float]]:
        v = self._vectors
        update_kernel(
            v["p"],
            v["t"],
            v["m"],
            v["v"],
            v["step"],
            *self._stack(batches),
            self._layout,
            self._grid,
            self._poly,
            self._hyper,
            apply,
            self._grads,
            self._stats,
        )
        return [{"loss": float(s[0]), "q": float(s[1]), "grad_norm": float(s[2])} for s in self._stats]

    def update(self, batches: Any) -> list[dict[str, float]]:
        """One TD step per seed on its batch (``Agent.learn`` with these batches); per seed loss, mean Q(s, a)
        and the gradient norm before clipping, as ``Agent.learn`` reports them."""
        out = self._run(batches, apply=True)
        for agent in self.agents:
            agent.update_count += 1
        return out

    def gradients(self, batches: Any) -> tuple[list[dict[str, np.ndarray]], list[dict[str, float]]]:
        """Debugging: per seed the gradient of the TD loss before clipping (named like model.parameters(),
        float32 like torch's ``.grad``) and the stats, changing nothing."""
        stats = self._run(batches, apply=False)
        return [self.unflatten(g) for g in self._grads], stats

    def unflatten(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """One seed's flat vector as copies shaped like the model's parameters, by name."""
        return {
            name: vector[self._bounds[slot] : self._bounds[slot + 1]].reshape(shape).copy()
            for name, slot, shape in zip(self.names, self._slots, self.shapes, strict=True)
        }
