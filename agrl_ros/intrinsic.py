"""Intrinsic-reward exploration baselines on the Dueling DQN backbone (paper §5.1): RND, ICM, SimHash.

Each module adds a bonus to the extrinsic reward inside the TD target, r + β·r_int(s'), and (RND, ICM)
trains its own networks on the same replay batch. Hyper-parameters follow the reference implementations,
adapted to a 36-value vector observation instead of Atari frames:

- RND (Burda et al. 2019, openai/random-network-distillation): fixed random target and trained predictor
  [36, 256, 256, 128] (a 128-d output: the size Table 5's 184,452 parameters imply; the reference's is
  512), predictor Adam lr 1e-4, each batch element used for the predictor loss with probability 0.25
  (``update_proportion``), the bonus ‖f̂(s') − f(s')‖² divided by the running std of the discounted
  intrinsic return (γ_int = 0.99), and intrinsic/extrinsic coefficients 1/2 → β = 0.5. The reference also
  whitens observations; ours are already normalised to [-1, 1] by the scenario.
- ICM (Pathak et al. 2017, pathak22/noreward-rl): encoder to a 128-d feature (the size Table 5's 251,911
  parameters imply with 256 hidden units; the reference's conv output is 288-d), inverse model
  [φ(s), φ(s')] → a and forward model [φ(s), a] → φ(s'), loss 0.8·L_inv + 0.2·L_fwd (``FORWARD_LOSS_WT``
  0.2), bonus η·½‖φ̂(s') − φ(s')‖² with η = 0.01 (``PREDICTION_BETA``), module lr 5e-3, i.e. 10× the
  default policy lr (``PREDICTION_LR_SCALE``); a constant that does not follow ``--set lr``.
- SimHash (Tang et al. 2017, #Exploration): φ(s) = sign(A s) with A ~ N(0, 1) of k = 32 bits, counts n(φ),
  bonus β/√n(φ(s')) with β = 0.01 (the paper's settings for its low-dimensional control tasks).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agrl_ros.replay import Batch


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class IntrinsicModule(nn.Module):
    """Interface: ``observe`` sees each new state, ``bonus`` gives β·r_int for a batch, ``loss`` trains, and
    ``bonus_and_loss`` gives both from one forward pass (what ``Agent.learn`` calls: the bonus and the loss are
    taken at the same parameters, before the step, so the pass they share gives each of them the same bits)."""

    name = "none"
    lr = 0.0  # 0: the module has no trainable parameters

    def observe(self, next_obs: np.ndarray) -> None:  # noqa: B027 - optional hook
        pass

    def bonus(self, batch: Batch) -> Tensor:
        raise NotImplementedError

    def loss(self, batch: Batch) -> Tensor | None:
        return None

    def bonus_and_loss(self, batch: Batch) -> tuple[Tensor, Tensor | None]:
        return self.bonus(batch), self.loss(batch)

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:  # noqa: B027 - optional hook
        pass


class RunningStd:
    """Welford running variance (the reference's RunningMeanStd, scalar case)."""

    def __init__(self) -> None:
        self.count, self.mean, self.m2 = 1e-4, 0.0, 0.0

    def update(self, x: float) -> None:
        self.count += 1
        delta = x - self.mean
        self.mean += delta / self.count
        self.m2 += delta * (x - self.mean)

    @property
    def std(self) -> float:
        return float(np.sqrt(self.m2 / self.count)) if self.count > 1 else 1.0


class RND(IntrinsicModule):
    name, lr = "rnd", 1e-4

    def __init__(
        self,
        n_features: int,
        embedding: int = 128,
        hidden: int = 256,
        beta: float = 0.5,
        update_proportion: float = 0.25,
        gamma_int: float = 0.99,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.beta, self.update_proportion, self.gamma_int = beta, update_proportion, gamma_int
        self.target = _mlp([n_features, hidden, hidden, embedding])
        self.predictor = _mlp([n_features, hidden, hidden, embedding])
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.return_std, self.running_return = RunningStd(), 0.0
        self.generator = torch.Generator().manual_seed(seed)

    def error(self, obs: Tensor) -> Tensor:
        return (self.predictor(obs) - self.target(obs)).pow(2).sum(-1)

    @torch.no_grad()
    def observe(self, next_obs: np.ndarray) -> None:
        # The reference normalises by the std of the discounted intrinsic return along the collected stream.
        r = float(self.error(torch.as_tensor(next_obs, dtype=torch.float32).unsqueeze(0)))
        self.running_return = self.running_return * self.gamma_int + r
        self.return_std.update(self.running_return)

    @torch.no_grad()
    def bonus(self, batch: Batch) -> Tensor:
        return self.beta * self.error(batch.next_obs) / max(self.return_std.std, 1e-8)

    def loss(self, batch: Batch) -> Tensor:
        return self.bonus_and_loss(batch)[1]

    def bonus_and_loss(self, batch: Batch) -> tuple[Tensor, Tensor]:
        squared = (self.predictor(batch.next_obs) - self.target(batch.next_obs)).pow(2)
        bonus = self.beta * squared.detach().sum(-1) / max(self.return_std.std, 1e-8)
        per_sample = squared.mean(-1)
        mask = (torch.rand(per_sample.shape, generator=self.generator) < self.update_proportion).float()
        return bonus, (per_sample * mask).sum() / mask.sum().clamp(min=1.0)

    def extra_state(self) -> dict[str, Any]:
        s = self.return_std
        return {"count": s.count, "mean": s.mean, "m2": s.m2, "running_return": self.running_return}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.return_std.count, self.return_std.mean, self.return_std.m2 = state["count"], state["mean"], state["m2"]
        self.running_return = state["running_return"]


class ICM(IntrinsicModule):
    name, lr = "icm", 5e-3  # a constant: 10 × the default policy lr 5e-4 (reference PREDICTION_LR_SCALE), not --set lr

    def __init__(
        self,
        n_features: int,
        n_actions: int,
        feature_dim: int = 128,
        hidden: int = 256,
        forward_weight: float = 0.2,
        eta: float = 0.01,
    ) -> None:
        super().__init__()
        self.n_actions, self.forward_weight, self.eta = n_actions, forward_weight, eta
        self.encoder = _mlp([n_features, hidden, feature_dim])
        self.inverse = _mlp([2 * feature_dim, hidden, n_actions])
        self.forward_model = _mlp([feature_dim + n_actions, hidden, feature_dim])

    def _forward_error(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor]:
        phi, phi_next = self.encoder(batch.obs), self.encoder(batch.next_obs)
        onehot = F.one_hot(batch.action, self.n_actions).float()
        predicted = self.forward_model(torch.cat([phi, onehot], -1))
        return 0.5 * (predicted - phi_next.detach()).pow(2).sum(-1), phi, phi_next

    @torch.no_grad()
    def bonus(self, batch: Batch) -> Tensor:
        return self.eta * self._forward_error(batch)[0]

    def loss(self, batch: Batch) -> Tensor:
        return self.bonus_and_loss(batch)[1]

    def bonus_and_loss(self, batch: Batch) -> tuple[Tensor, Tensor]:
        forward_error, phi, phi_next = self._forward_error(batch)
        inverse = F.cross_entropy(self.inverse(torch.cat([phi, phi_next], -1)), batch.action)
        loss = (1 - self.forward_weight) * inverse + self.forward_weight * forward_error.mean()
        return self.eta * forward_error.detach(), loss


class SimHash(IntrinsicModule):
    name = "simhash"

    def __init__(self, n_features: int, bits: int = 32, beta: float = 0.01, seed: int = 0) -> None:
        super().__init__()
        if bits > 62:
            raise ValueError("SimHash keys are packed into int64: at most 62 bits")
        rng = np.random.default_rng(seed)
        self.projection = rng.standard_normal((n_features, bits)).astype(np.float32)
        self.powers = (1 << np.arange(bits, dtype=np.int64)).astype(np.int64)
        self.beta, self.counts = beta, {}

    def keys(self, obs: np.ndarray) -> np.ndarray:
        bits = (np.atleast_2d(obs) @ self.projection) > 0
        return bits.astype(np.int64) @ self.powers

    def observe(self, next_obs: np.ndarray) -> None:
        key = int(self.keys(next_obs)[0])
        self.counts[key] = self.counts.get(key, 0) + 1

    @torch.no_grad()
    def bonus(self, batch: Batch) -> Tensor:
        counts = np.array([self.counts.get(int(k), 0) for k in self.keys(batch.next_obs.numpy())], dtype=np.float32)
        return torch.from_numpy(self.beta / np.sqrt(np.maximum(counts, 1.0)))

    def extra_state(self) -> dict[str, Any]:
        keys = torch.tensor(list(self.counts), dtype=torch.int64)
        return {"keys": keys, "counts": torch.tensor(list(self.counts.values()), dtype=torch.int64)}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.counts = dict(zip(state["keys"].tolist(), state["counts"].tolist(), strict=True))


def build_intrinsic(
    name: str | None, n_features: int, n_actions: int, seed: int = 0, weight: float | None = None
) -> IntrinsicModule | None:
    """The module ``name`` with its bonus coefficient ``weight`` (RND's β, ICM's η, SimHash's β); None keeps
    the reference's (0.5, 0.01, 0.01). ``TrainConfig.bonus_weight`` carries it, so a run's checkpoint rebuilds it."""
    if name is None:
        return None
    coefficient = {} if weight is None else {"eta" if name == "icm" else "beta": float(weight)}
    if name == "rnd":
        return RND(n_features, seed=seed, **coefficient)
    if name == "icm":
        return ICM(n_features, n_actions, **coefficient)
    if name == "simhash":
        return SimHash(n_features, seed=seed, **coefficient)
    raise ValueError(f"unknown intrinsic module {name!r} (rnd, icm, simhash)")
