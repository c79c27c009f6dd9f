"""A fused KAN training step: S independent PAE-KAN / KAN-IDRL learners updated in one compiled call.

``FusedKANUpdate`` takes over S agents' networks, targets and Adam state and steps them all with one call of
``agrl_ros.kan_update_kernel.update_kernel`` (what it computes, and to which precision, is described there):
per seed what ``Agent.learn`` does in torch, which the tests hold it to.

Memory: each seed's parameters, target and Adam state are flat float32 vectors that its torch modules share
(``agrl_ros.seed_vectors.take_over``): torch and the kernel hold one copy, so ``Agent.save``, ``Agent.learn``,
the decision kernel and checkpoints see every fused step as it lands, with nothing to copy back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import torch
from numba import float32

from agrl_ros.agents import Agent
from agrl_ros.kan_update_kernel import N_TENSORS, update_kernel
from agrl_ros.models import PAEKAN
from agrl_ros.seed_vectors import take_over


@dataclass
class StackedBatch:
    """S batches as the kernel reads them (``FusedKANUpdate.stack``); passed to ``update`` it is not checked again."""

    obs: np.ndarray  # [S, B, F] float32
    action: np.ndarray  # [S, B] int64
    reward: np.ndarray  # [S, B] float32
    next_obs: np.ndarray  # [S, B, F] float32
    terminated: np.ndarray  # [S, B] float32 (1 = no bootstrap)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.obs, self.action, self.reward, self.next_obs, self.terminated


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
    ``Agent.learn`` on an adopted agent stays valid (it steps the same memory). Anything that took views of
    the parameters before adoption holds the old storage: the agent's own decision engine is rebuilt here;
    build any other engine after this object.
    """

    def __init__(self, agents: Sequence[Agent], threads: int = 1) -> None:
        agents = list(agents)
        if not agents:
            raise ValueError("the fused KAN update needs at least one agent")
        if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
            raise ValueError(f"threads must lie in [1, {numba.config.NUMBA_NUM_THREADS}], got {threads}")
        _check_same(agents)
        self.agents = agents
        # Seeds run in parallel over this many numba threads. One by default: numba's OpenMP workers spin
        # between calls, taking the core that the envs or other runs need on a small shared machine.
        self.threads = threads
        model = agents[0].model
        named = list(model.named_parameters())
        self.names = [name for name, _ in named]
        self.shapes = [tuple(q.shape) for _, q in named]
        sizes = [q.numel() for _, q in named]
        if model.gate is None:  # the gate's slot in the layout is empty
            sizes, self._slots = [0, *sizes], list(range(1, N_TENSORS))
        else:
            self._slots = list(range(N_TENSORS))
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

    def _views(self, vector: torch.Tensor) -> list[torch.Tensor]:
        """Views of one seed's vector, one per parameter tensor in model.parameters() order."""
        return [
            vector[self._bounds[slot] : self._bounds[slot + 1]].view(shape)
            for slot, shape in zip(self._slots, self.shapes, strict=True)
        ]

    def _adopt(self, agent: Agent) -> None:
        for key, vector in take_over(agent, self.n_params, self._views, self._slots, N_TENSORS).items():
            self._vectors[key].append(vector)

    def stack(self, batches: Any) -> StackedBatch:
        """obs [S, B, F], action [S, B], reward [S, B], next_obs [S, B, F], terminated [S, B] as the kernel's
        arrays, from one object with those stacked fields (arrays or tensors) or a sequence of S
        ``replay.Batch``; checked against this update's seeds and model."""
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
        return StackedBatch(obs, action, reward, next_obs, terminated)

    def gather(self, slots: Sequence[np.ndarray]) -> StackedBatch:
        """Seed s's batch at ``slots[s]`` of its agent's replay (what ``replay.gather`` takes), copied once into
        the kernel's arrays: cheaper than S ``replay.gather`` batches (tensors, casts) stacked afterwards."""
        if len(slots) != self.n_seeds:
            raise ValueError(f"{len(slots)} slot arrays for {self.n_seeds} seeds")
        batch = len(slots[0])
        if batch == 0 or any(len(idx) != batch for idx in slots):
            raise ValueError("every seed's batch must have the same, non-zero size")
        n_features = int(self._layout[0])
        obs, next_obs = (np.empty((self.n_seeds, batch, n_features), np.float32) for _ in range(2))
        action = np.empty((self.n_seeds, batch), np.int64)
        reward, terminated = (np.empty((self.n_seeds, batch), np.float32) for _ in range(2))
        for s, (agent, idx) in enumerate(zip(self.agents, slots, strict=True)):
            replay = agent.replay
            np.take(replay.obs, idx, axis=0, out=obs[s])
            np.take(replay.next_obs, idx, axis=0, out=next_obs[s])
            action[s], reward[s], terminated[s] = replay.action[idx], replay.reward[idx], replay.terminated[idx]
        return StackedBatch(obs, action, reward, next_obs, terminated)

    def _run(self, batches: Any, apply: bool) -> list[dict[str, float]]:
        arrays = (batches if isinstance(batches, StackedBatch) else self.stack(batches)).arrays()
        caller_threads = numba.get_num_threads()  # a per-thread setting: restored for the caller's other code
        numba.set_num_threads(self.threads)
        try:
            self._call(arrays, apply)
        finally:
            numba.set_num_threads(caller_threads)
        return [{"loss": float(s[0]), "q": float(s[1]), "grad_norm": float(s[2])} for s in self._stats]

    def _call(self, arrays: tuple[np.ndarray, ...], apply: bool) -> None:
        v = self._vectors
        update_kernel(
            v["p"],
            v["t"],
            v["m"],
            v["v"],
            v["step"],
            *arrays,
            self._layout,
            self._grid,
            self._poly,
            self._hyper,
            apply,
            self._grads,
            self._stats,
        )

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
