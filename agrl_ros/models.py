"""Q-networks: the KAN layer, the prior-attention gate, PAE-KAN (paper §3.2.1) and the MLP baselines.

Shapes: a batch of states is ``[B, F]``; Q-values are ``[B, A]``. Every network keeps the keyword
arguments it was built with in ``.config`` so that ``build_model(model.config)`` rebuilds it (checkpoints
store that dict, never a pickled object).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _uniform_bspline_polynomials(order: int) -> Tensor:
    """M with [1, f, f², …] @ M = the order+1 non-zero uniform B-spline values at offset f ∈ [0, 1] in a cell
    (basis j of the cell first). Found by evaluating the recursion on a unit grid and solving for M."""
    grid = torch.arange(-order, order + 2, dtype=torch.float64)  # knots of the order+1 splines over cell [0, 1)
    f = torch.linspace(0.0, 0.999, order + 1, dtype=torch.float64).unsqueeze(-1)
    b = ((f >= grid[:-1]) & (f < grid[1:])).double()
    for p in range(1, order + 1):
        b = (f - grid[: -(p + 1)]) / p * b[:, :-1] + (grid[p + 1 :] - f) / p * b[:, 1:]
    vandermonde = f ** torch.arange(order + 1, dtype=torch.float64)
    return torch.linalg.solve(vandermonde, b).float()


class KANLayer(nn.Module):
    """A Kolmogorov–Arnold layer: every edge i→j carries its own univariate function

        phi_ji(x_i) = w_base_ji · SiLU(x_i) + w_scale_ji · Σ_c c_jic · B_c(x_i)

    with B_c the cubic B-splines on a uniform grid of ``grid_size`` intervals over ``grid_range``
    (grid 5, order 3 → 8 coefficients, so 10 parameters per edge, as in the paper's Table 5). Node j's
    output is Σ_i phi_ji(x_i); there is no bias, so LRP's denominators are exactly the node activations.

    Outside ``grid_range`` the spline is held at its boundary value (its input is clamped) while the SiLU
    branch sees the raw input: a point on or beyond the upper knot never gets a silently all-zero basis.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        grid_size: int = 5,
        spline_order: int = 3,
        grid_range: tuple[float, float] = (-1.0, 1.0),
    ) -> None:
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.spline_order = spline_order
        self.grid_range = (float(grid_range[0]), float(grid_range[1]))
        lo, hi = self.grid_range
        step = (hi - lo) / grid_size
        knots = torch.linspace(lo - spline_order * step, hi + spline_order * step, grid_size + 2 * spline_order + 1)
        knots[spline_order], knots[spline_order + grid_size] = lo, hi  # exact ends: partition of unity at ±1
        self.register_buffer("knots", knots)
        self.grid_size, self.n_basis = grid_size, grid_size + spline_order
        self.register_buffer("cell_polynomials", _uniform_bspline_polynomials(spline_order), persistent=False)
        self.register_buffer("window", torch.arange(spline_order + 1), persistent=False)
        n_basis = self.n_basis
        self.base_weight = nn.Parameter(torch.empty(out_features, in_features))
        self.spline_weight = nn.Parameter(torch.empty(out_features, in_features, n_basis))
        self.spline_scale = nn.Parameter(torch.ones(out_features, in_features))
        nn.init.kaiming_uniform_(self.base_weight, a=5**0.5)
        nn.init.normal_(self.spline_weight, std=0.1 / in_features**0.5)

    def basis(self, x: Tensor) -> Tensor:
        """B-spline basis values ``[B, in, n_basis]``.

        On a uniform grid every B-spline of the order is the same polynomial of the position inside its cell,
        so instead of the Cox–de Boor recursion (dozens of tiny tensor ops, which dominate at batch 1) the
        order + 1 non-zero bases of a point are one small matmul, scattered into place. ``cox_de_boor`` is the
        general recursion that the tests compare this with.
        """
        lo, hi = self.grid_range
        u = (x.clamp(lo, hi) - lo) * (self.grid_size / (hi - lo))
        cell = u.floor().clamp_(max=self.grid_size - 1)  # x == hi belongs to the last cell, at f = 1
        f = (u - cell).unsqueeze(-1)
        powers = [torch.ones_like(f), f]
        for _ in range(self.spline_order - 1):  # f^k by repeated products: for cubics exactly f * f * f
            powers.append(powers[-1] * f)
        powers = torch.cat(powers[: self.spline_order + 1], -1)
        weights = powers @ self.cell_polynomials  # [B, in, order + 1]
        index = cell.long().unsqueeze(-1) + self.window
        return weights.new_zeros(*x.shape, self.n_basis).scatter_(-1, index, weights)

    def cox_de_boor(self, x: Tensor) -> Tensor:
        """The general B-spline recursion on the knot vector (reference for ``basis``)."""
        t = self.knots
        x = x.clamp(*self.grid_range).unsqueeze(-1)
        b = ((x >= t[:-1]) & (x < t[1:])).to(x.dtype)
        # x == hi lies in the half-open interval starting at hi, which exists because the grid is extended.
        for p in range(1, self.spline_order + 1):
            left = (x - t[: -(p + 1)]) / (t[p:-1] - t[: -(p + 1)]) * b[..., :-1]
            right = (t[p + 1 :] - x) / (t[p + 1 :] - t[1:-p]) * b[..., 1:]
            b = left + right
        return b

    def edges(self, x: Tensor) -> Tensor:
        """Per-edge outputs phi ``[B, out, in]`` (what LRP-KAN redistributes)."""
        # Σ_c B_c(x_i)·c_jic as one batched matmul over inputs (einsum costs ~3x more at batch 1).
        spline = torch.bmm(self.basis(x).transpose(0, 1), self.spline_weight.permute(1, 2, 0)).permute(1, 2, 0)
        return F.silu(x).unsqueeze(1) * self.base_weight + spline * self.spline_scale

    def forward(self, x: Tensor) -> Tensor:
        return self.edges(x).sum(-1)


def gate_logits_from_importance(importance: Tensor, eps: float = 1e-8, clip: float = 1e-2) -> Tensor:
    """Eq. 16–17: min–max scale the global importance u, then take its logit.

    ũ is clipped to [clip, 1 − clip] first: the least and most important features would otherwise get
    logits of ±inf (a dead, untrainable gate).
    """
    u = importance.to(torch.float32)
    scaled = (u - u.min()) / (u.max() - u.min() + eps)
    scaled = scaled.clamp(clip, 1.0 - clip)
    return torch.log(scaled / (1.0 - scaled))


class PriorAttentionGate(nn.Module):
    """Eq. 5–6: ŝ = g ⊙ s with g = λ·σ(z). Logits z = 0 (the "uniform" prior) give g = λ/2 = 1 for λ = 2."""

    def __init__(self, n_features: int, scale: float = 2.0) -> None:
        super().__init__()
        self.scale = scale
        self.logits = nn.Parameter(torch.zeros(n_features))

    def gate(self) -> Tensor:
        return self.scale * torch.sigmoid(self.logits)

    @torch.no_grad()
    def init_from_importance(self, importance: Tensor, clip: float = 1e-2) -> None:
        self.logits.copy_(gate_logits_from_importance(torch.as_tensor(importance), clip=clip))

    def forward(self, s: Tensor) -> Tensor:
        return s * self.gate()


@dataclass
class KANTrace:
    """Everything one PAE-KAN forward pass computes, kept for LRP-KAN (agrl_ros.attribution)."""

    shared_edges: Tensor  # phi of the shared layer      [B, H, F]
    hidden: Tensor  # its node activations              [B, H]
    value_edges: Tensor  # phi of the value head          [B, 1, H]
    advantage_edges: Tensor  # phi of the advantage head  [B, A, H]
    q: Tensor  # Q = V + A − mean(A)                        [B, A]


class PAEKAN(nn.Module):
    """Prior-Attention-Enhanced KAN in a Dueling DQN (eq. 2, 5–7).

    gate → shared KAN [F → hidden] → value KAN [hidden → 1] and advantage KAN [hidden → A] (``heads``),
    Q = V + A − mean(A). ``gate=False`` is the KAN-IDRL backbone. ``PAEKAN(36, 3)`` has 2,436 trainable
    parameters and ``PAEKAN(36, 3, gate=False)`` 2,400 (paper Table 5).
    """

    def __init__(
        self,
        n_features: int,
        n_actions: int,
        gate: bool = True,
        hidden: int = 6,
        gate_scale: float = 2.0,
        grid_size: int = 5,
        spline_order: int = 3,
    ) -> None:
        super().__init__()
        self.config: dict[str, Any] = {
            "kind": "paekan",
            "n_features": n_features,
            "n_actions": n_actions,
            "gate": gate,
            "hidden": hidden,
            "gate_scale": gate_scale,
            "grid_size": grid_size,
            "spline_order": spline_order,
        }
        self.n_features, self.n_actions = n_features, n_actions
        self.gate = PriorAttentionGate(n_features, gate_scale) if gate else None
        kan = {"grid_size": grid_size, "spline_order": spline_order}
        self.shared = KANLayer(n_features, hidden, **kan)
        # The value [hidden → 1] and advantage [hidden → A] KANs read the same hidden nodes, so they are kept
        # as the rows of one layer (row 0: V, rows 1…A: A): the same 240 edges, one basis evaluation.
        self.heads = KANLayer(hidden, 1 + n_actions, **kan)

    def trace(self, s: Tensor) -> KANTrace:
        x = self.gate(s) if self.gate is not None else s
        shared_edges = self.shared.edges(x)
        hidden = shared_edges.sum(-1)
        head_edges = self.heads.edges(hidden)
        value_edges, advantage_edges = head_edges[:, :1], head_edges[:, 1:]
        value, advantage = value_edges.sum(-1), advantage_edges.sum(-1)
        q = value + advantage - advantage.mean(-1, keepdim=True)
        return KANTrace(shared_edges, hidden, value_edges, advantage_edges, q)

    def forward(self, s: Tensor) -> Tensor:
        return self.trace(s).q


class MLPQNetwork(nn.Module):
    """The DQN-family baselines: an MLP trunk (paper: [256, 256], ReLU), plain or dueling head.

    With dueling heads on 36 inputs and 3 actions this has the paper's 76,292 parameters (Table 5).
    """

    def __init__(
        self, n_features: int, n_actions: int, hidden: tuple[int, ...] = (256, 256), dueling: bool = False
    ) -> None:
        super().__init__()
        self.config = {
            "kind": "mlp",
            "n_features": n_features,
            "n_actions": n_actions,
            "hidden": list(hidden),
            "dueling": dueling,
        }
        self.n_features, self.n_actions = n_features, n_actions
        layers: list[nn.Module] = []
        width = n_features
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        self.trunk = nn.Sequential(*layers)
        self.dueling = dueling
        self.value = nn.Linear(width, 1) if dueling else None
        self.head = nn.Linear(width, n_actions)

    def forward(self, s: Tensor) -> Tensor:
        z = self.trunk(s)
        if self.value is None:
            return self.head(z)
        advantage = self.head(z)
        return self.value(z) + advantage - advantage.mean(-1, keepdim=True)


def build_model(config: dict[str, Any]) -> nn.Module:
    """Rebuild a network from its ``.config`` (as stored in checkpoints)."""
    kwargs = {k: v for k, v in config.items() if k != "kind"}
    if config["kind"] == "paekan":
        return PAEKAN(**kwargs)
    if config["kind"] == "mlp":
        kwargs["hidden"] = tuple(kwargs["hidden"])
        return MLPQNetwork(**kwargs)
    raise ValueError(f"unknown model kind {config['kind']!r} (expected 'paekan' or 'mlp')")


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
