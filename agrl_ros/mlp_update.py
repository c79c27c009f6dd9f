"""A stacked MLP training step: S independent DQN / Double DQN / Dueling DQN / SimHash learners in one call.

``StackedMLPUpdate`` takes over S agents' MLP Q-networks, targets and Adam state and makes, per seed, the
update ``Agent.learn`` makes (eq. 3–4, ``agents.td_target``): the TD target from the target network (Double
DQN: the online network picks a*), the mean squared TD error, its gradient, the gradient clipped to
``grad_clip`` by that seed's own norm (``clip_grad_norm_``), one Adam step (``torch.optim.Adam``'s
multi-tensor formula, bias correction from that seed's own step count) and the Polyak target update. The S
seeds' matrix products are batched (``torch.baddbmm`` over weights stacked [S, out, in]) and the elementwise
steps are multi-tensor ops over S vectors, so one update costs a fixed number of torch calls, not S times it.

Precision: every operation is per seed (no value crosses seeds), so a seed's result does not depend on its
batch neighbours: S seeds in one call equal S one-seed calls bit for bit (``tests/unit/test_mlp_update.py``).
Against ``Agent.learn`` the backward pass is written out by hand (the same products, summed in other orders
than autograd's), so the two agree within float32 rounding, not bit for bit.

Memory: as in ``agrl_ros.kan_update``, each seed's parameters, target and Adam state are flat float32 vectors
that its torch modules share (``agrl_ros.seed_vectors.take_over``), so ``Agent.save``, ``Agent.learn`` and
checkpoints see every step as it lands. Each call copies the S parameter (and target) vectors into one
stacked buffer for the batched products: a memory copy, small beside the products.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from agrl_ros.agents import Agent
from agrl_ros.intrinsic import SimHash
from agrl_ros.models import MLPQNetwork
from agrl_ros.replay import Batch
from agrl_ros.seed_vectors import take_over

CLIP_EPS = 1e-6  # clip_grad_norm_'s max_norm / (total_norm + 1e-6)


@dataclass
class StackedBatch:
    """S batches stacked: obs [S, B, F], action [S, B], reward [S, B], next_obs [S, B, F], terminated [S, B]."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    terminated: Tensor  # float32, 1 = no bootstrap


def _check_same(agents: Sequence[Agent]) -> None:
    """One stacked step needs one architecture and one set of update settings across the seeds."""
    first = agents[0]
    for agent in agents:
        model = agent.model
        if not isinstance(model, MLPQNetwork):
            raise TypeError(f"the stacked MLP update needs MLPQNetwork models, not {type(model).__name__}")
        if model.config != first.model.config or agent.spec.double != first.spec.double:
            raise ValueError(f"seed {agent.seed}: model or target rule differs from the first seed's")
        if agent.intrinsic is not None and not isinstance(agent.intrinsic, SimHash):
            raise ValueError(f"method {agent.method!r}: the stacked MLP update has no trained intrinsic module")
        for name in ("gamma", "tau", "lr", "grad_clip", "batch_size"):
            if getattr(agent.config, name) != getattr(first.config, name):
                raise ValueError(f"seed {agent.seed}: {name} differs from the first seed's")
        groups = agent.optimizer.param_groups
        if not isinstance(agent.optimizer, torch.optim.Adam) or len(groups) != 1:
            raise TypeError("the stacked MLP update replaces a torch.optim.Adam with one parameter group")
        group, first_group = groups[0], first.optimizer.param_groups[0]
        settings = ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize", "capturable")
        if group["weight_decay"] or group["amsgrad"] or group["maximize"] or group["capturable"]:
            raise ValueError("the stacked MLP update has no weight decay, AMSGrad, maximize or capturable Adam")
        if any(group[k] != first_group[k] for k in settings):
            raise ValueError(f"seed {agent.seed}: Adam settings differ from the first seed's")
        if [id(q) for q in group["params"]] != [id(q) for q in model.parameters()]:
            raise ValueError("the optimiser must hold exactly the model's parameters, in their order")
        if any(q.dtype != torch.float32 for q in model.parameters()):
            raise TypeError("the stacked MLP update is for float32 parameters")


class StackedMLPUpdate:
    """S agents' TD updates in one call; the agents' torch modules and Adam state become views of the per-seed
    vectors this object owns (module docstring), so they stay usable and current.

    A caller that replaces an agent's optimiser state (``optimizer.load_state_dict``) breaks the sharing: build
    a new StackedMLPUpdate after that (``Agent.load`` builds fresh agents, so resuming is that case).
    """

    def __init__(self, agents: Sequence[Agent]) -> None:
        agents = list(agents)
        if not agents:
            raise ValueError("the stacked MLP update needs at least one agent")
        _check_same(agents)
        self.agents = agents
        model = agents[0].model
        named = list(model.named_parameters())
        self.names = [name for name, _ in named]
        self.shapes = [tuple(q.shape) for _, q in named]
        sizes = [q.numel() for _, q in named]
        self._bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.n_params = int(self._bounds[-1])
        self.n_trunk = len(model.config["hidden"])
        self.dueling = bool(model.config["dueling"])
        self.double = agents[0].spec.double
        cfg, group = agents[0].config, agents[0].optimizer.param_groups[0]
        self.gamma, self.tau, self.grad_clip = float(cfg.gamma), float(cfg.tau), float(cfg.grad_clip)
        self.lr, (self.beta1, self.beta2), self.eps = float(group["lr"]), group["betas"], float(group["eps"])
        self._vectors: dict[str, list[Tensor]] = {key: [] for key in ("p", "t", "m", "v", "step")}
        for agent in agents:
            self._adopt(agent)
        s = len(agents)
        self._stacked_p, self._stacked_t = torch.empty(s, self.n_params), torch.empty(s, self.n_params)
        self._weights_p, self._weights_t = self._layers(self._stacked_p), self._layers(self._stacked_t)
        self._grads = torch.empty(s, self.n_params)
        self._grad_rows = list(self._grads.unbind(0))
        # per seed and parameter tensor, what clip_grad_norm_ takes one norm of
        self._grad_pieces = [piece for row in self._grad_rows for piece in self._split(row)]

    @property
    def n_seeds(self) -> int:
        return len(self.agents)

    def _split(self, vector: Tensor) -> list[Tensor]:
        """Views of one seed's vector, one per parameter tensor in model.parameters() order."""
        b = self._bounds
        return [vector[b[k] : b[k + 1]].view(shape) for k, shape in enumerate(self.shapes)]

    def _layers(self, stacked: Tensor) -> dict[str, tuple[Tensor, Tensor]]:
        """Per layer name (``trunk.0``, ..., ``value``, ``head``) its weight [S, out, in] and bias [S, 1, out],
        views of the stacked [S, n_params] buffer."""
        b, s, out = self._bounds, stacked.shape[0], {}
        for k, (name, shape) in enumerate(zip(self.names, self.shapes, strict=True)):
            layer, kind = name.rsplit(".", 1)
            view = stacked[:, b[k] : b[k + 1]]
            out.setdefault(layer, {})[kind] = view.view(s, *shape) if kind == "weight" else view.view(s, 1, *shape)
        return {layer: (parts["weight"], parts["bias"]) for layer, parts in out.items()}

    def _adopt(self, agent: Agent) -> None:
        slots = range(len(self.shapes))  # one Adam step per parameter tensor, as torch keeps them
        for key, vector in take_over(agent, self.n_params, self._split, slots, len(self.shapes)).items():
            self._vectors[key].append(torch.from_numpy(vector))

    def gather(self, slots: Sequence[np.ndarray]) -> StackedBatch:
        """Seed s's batch at ``slots[s]`` of its agent's replay (what ``replay.gather`` takes), stacked."""
        if len(slots) != self.n_seeds:
            raise ValueError(f"{len(slots)} slot arrays for {self.n_seeds} seeds")
        batch = len(slots[0])
        if batch == 0 or any(len(idx) != batch for idx in slots):
            raise ValueError("every seed's batch must have the same, non-zero size")
        n_features = self.agents[0].model.n_features
        obs, next_obs = (np.empty((self.n_seeds, batch, n_features), np.float32) for _ in range(2))
        action = np.empty((self.n_seeds, batch), np.int64)
        reward, terminated = (np.empty((self.n_seeds, batch), np.float32) for _ in range(2))
        for s, (agent, idx) in enumerate(zip(self.agents, slots, strict=True)):
            replay = agent.replay
            np.take(replay.obs, idx, axis=0, out=obs[s])
            np.take(replay.next_obs, idx, axis=0, out=next_obs[s])
            action[s], reward[s], terminated[s] = replay.action[idx], replay.reward[idx], replay.terminated[idx]
        arrays = (obs, action, reward, next_obs, terminated)
        return StackedBatch(*(torch.from_numpy(a) for a in arrays))

    def stack(self, batches: Sequence[Batch]) -> StackedBatch:
        """S ``replay.Batch`` (one per seed, in order) as one StackedBatch."""
        if len(batches) != self.n_seeds:
            raise ValueError(f"{len(batches)} batches for {self.n_seeds} seeds")
        fields = ("obs", "action", "reward", "next_obs", "terminated")
        return StackedBatch(*(torch.stack([getattr(b, name) for b in batches]) for name in fields))

    # ---- the network, batched over seeds -------------------------------------------------------------------
    def _head(self, layers: dict[str, tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
        """The output layer's weight [S, O, H] and bias [S, 1, O]; dueling: value and advantage as one layer
        (rows 0 and 1..A). One product for both: a one-column product takes a path whose sums depend on S."""
        if not self.dueling:
            return layers["head"]
        (v_weight, v_bias), (a_weight, a_bias) = layers["value"], layers["head"]
        return torch.cat([v_weight, a_weight], 1), torch.cat([v_bias, a_bias], 2)

    def _forward(
        self, layers: dict[str, tuple[Tensor, Tensor]], x: Tensor, head: tuple[Tensor, Tensor]
    ) -> tuple[Tensor, list[Tensor]]:
        """Q [S, B, A] and the trunk's activations (input first), as MLPQNetwork.forward computes them."""
        acts = [x]
        for i in range(self.n_trunk):
            weight, bias = layers[f"trunk.{2 * i}"]
            acts.append(torch.relu(torch.baddbmm(bias, acts[-1], weight.transpose(1, 2))))
        out = torch.baddbmm(head[1], acts[-1], head[0].transpose(1, 2))
        if not self.dueling:
            return out, acts
        value, advantage = out[..., :1], out[..., 1:]
        return value + advantage - advantage.mean(-1, keepdim=True), acts

    def _backward(self, d_q: Tensor, acts: list[Tensor], head: tuple[Tensor, Tensor]) -> None:
        """The loss gradient w.r.t. every parameter from d loss / d Q [S, B, A], written into ``self._grads``."""
        layers, grads = self._weights_p, {}
        z = acts[-1]
        if self.dueling:  # Q = V + A − mean(A): d/dV = Σ_a dQ, d/dA = dQ − mean_a dQ
            d_value = d_q.sum(-1, keepdim=True)
            d_out = torch.cat([d_value, d_q - d_value / d_q.shape[-1]], -1)
        else:
            d_out = d_q
        d_weight, d_bias = torch.bmm(d_out.transpose(1, 2), z), d_out.sum(1)
        if self.dueling:
            grads["value"], grads["head"] = (d_weight[:, :1], d_bias[:, :1]), (d_weight[:, 1:], d_bias[:, 1:])
        else:
            grads["head"] = (d_weight, d_bias)
        d_z = torch.bmm(d_out, head[0])
        for i in reversed(range(self.n_trunk)):
            d_pre = d_z * (acts[i + 1] > 0)  # ReLU's gradient: where its output is positive
            grads[f"trunk.{2 * i}"] = (torch.bmm(d_pre.transpose(1, 2), acts[i]), d_pre.sum(1))
            if i > 0:
                d_z = torch.bmm(d_pre, layers[f"trunk.{2 * i}"][0])
        s = d_q.shape[0]
        pieces = []
        for name in self.names:
            layer, kind = name.rsplit(".", 1)
            pieces.append(grads[layer][0 if kind == "weight" else 1].reshape(s, -1))
        torch.cat(pieces, dim=1, out=self._grads)

    def _td_target(self, batch: StackedBatch, bonus: Tensor | None, head: tuple[Tensor, Tensor]) -> Tensor:
        """``agents.td_target`` per seed: y = r (+ bonus) + γ(1 − terminated)·Q'(s', a*)."""
        q_next_target, _ = self._forward(self._weights_t, batch.next_obs, self._head(self._weights_t))
        if self.double:
            best = self._forward(self._weights_p, batch.next_obs, head)[0].argmax(-1, keepdim=True)
            q_next = q_next_target.gather(-1, best).squeeze(-1)
        else:
            q_next = q_next_target.max(-1).values
        reward = batch.reward if bonus is None else batch.reward + bonus
        return reward + self.gamma * (1.0 - batch.terminated) * q_next

    def _bonus(self, batch: StackedBatch) -> Tensor | None:
        """SimHash's count bonus per seed (its own counts), [S, B]; None without an intrinsic module."""
        if self.agents[0].intrinsic is None:
            return None
        out = []
        for s, agent in enumerate(self.agents):
            one = Batch(batch.obs[s], batch.action[s], batch.reward[s], batch.next_obs[s], batch.terminated[s], None)
            out.append(agent.intrinsic.bonus(one))
        return torch.stack(out)

    # ---- clipping, Adam, Polyak ---------------------------------------------------------------------------------
    def _clip(self) -> Tensor:
        """``clip_grad_norm_`` per seed: its total norm over its own tensors; returns the norms before clipping."""
        norms = torch.stack(torch._foreach_norm(self._grad_pieces, 2.0)).view(self.n_seeds, len(self.shapes))
        total = torch.linalg.vector_norm(norms, 2.0, dim=1)
        coef = torch.clamp(self.grad_clip / (total + CLIP_EPS), max=1.0)
        self._grads.mul_(coef.unsqueeze(1))
        return total

    def _adam(self) -> None:
        """``torch.optim.Adam`` (foreach, not capturable) on each seed's vector, with that seed's step count."""
        v = self._vectors
        torch._foreach_add_(v["step"], 1.0)
        steps = [float(step[0]) for step in v["step"]]
        step_size = [(self.lr / (1 - self.beta1**t)) * -1 for t in steps]
        bias_correction2_sqrt = [(1 - self.beta2**t) ** 0.5 for t in steps]
        grads = self._grad_rows
        torch._foreach_lerp_(v["m"], grads, 1 - self.beta1)
        torch._foreach_mul_(v["v"], self.beta2)
        torch._foreach_addcmul_(v["v"], grads, grads, 1 - self.beta2)
        denom = torch._foreach_sqrt(v["v"])
        torch._foreach_div_(denom, bias_correction2_sqrt)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(v["p"], v["m"], denom, step_size)

    @torch.no_grad()
    def update(self, batch: StackedBatch) -> list[dict[str, float]]:
        """One TD step per seed on its batch (``Agent.learn`` with these batches); per seed the TD loss, mean
        Q(s, a) and the gradient norm before clipping (and SimHash's mean bonus), as ``Agent.learn`` reports."""
        torch.stack(self._vectors["p"], out=self._stacked_p)
        torch.stack(self._vectors["t"], out=self._stacked_t)
        bonus = self._bonus(batch)
        head = self._head(self._weights_p)
        y = self._td_target(batch, bonus, head)
        q_all, acts = self._forward(self._weights_p, batch.obs, head)
        index = batch.action.unsqueeze(-1)
        q = q_all.gather(-1, index).squeeze(-1)
        error = q - y
        # per-seed means one row at a time: a reduction over dim 1 of [S, B] may group its sums by S
        loss = [float(torch.nn.functional.mse_loss(row, target)) for row, target in zip(q, y, strict=True)]
        d_q = torch.zeros_like(q_all).scatter_(-1, index, (2.0 / q.shape[1] * error).unsqueeze(-1))
        self._backward(d_q, acts, head)
        grad_norm = self._clip()
        self._adam()
        torch._foreach_lerp_(self._vectors["t"], self._vectors["p"], self.tau)
        for agent in self.agents:
            agent.update_count += 1
        stats = [
            {"loss": a, "q": b, "grad_norm": c}
            for a, b, c in zip(loss, [float(row.mean()) for row in q], grad_norm.tolist(), strict=True)
        ]
        if bonus is not None:
            for row, seed_bonus in zip(stats, bonus, strict=True):
                row["intrinsic"] = float(seed_bonus.mean())
        return stats
