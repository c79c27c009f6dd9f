"""Value-based agents: DQN, Double DQN, Dueling DQN, KAN-IDRL, AGRL and its ablations, RND/ICM/SimHash.

One ``Agent`` class covers every method of paper §5; ``hyperparams.METHODS`` says what differs (backbone,
target rule, gate and prior, exploration metric, intrinsic bonus). The same object serves the in-process
training loop and the ROS trainer node: ``act`` → ``observe`` → ``learn``, and ``save`` for checkpoints.

TD learning (eq. 3–4): loss = mean (y − Q(s, a))², y = r + γ·(1 − terminated)·Q'(s', a*) with
a* = argmax Q'(s', ·) (DQN) or argmax Q(s', ·) (Double DQN). Truncated transitions bootstrap. The target
network follows by Polyak averaging, θ' ← τθ + (1 − τ)θ' after every update (Table 2's soft update rate).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agrl_ros.checkpoint import (
    CheckpointError,
    Prior,
    atomic_torch_save,
    load_checkpoint,
    load_prior,
    safe_torch_load,
    save_checkpoint,
)
from agrl_ros.exploration import AttributionGuidedPolicy, Decision, EpsilonSchedule
from agrl_ros.files import rng_from_text, rng_to_text
from agrl_ros.hyperparams import MethodSpec, TrainConfig, method_spec, scenario_config
from agrl_ros.intrinsic import IntrinsicModule, build_intrinsic
from agrl_ros.models import PAEKAN, MLPQNetwork
from agrl_ros.replay import Batch, ReplayBuffer

STATE_FORMAT = "agrl_ros.agent_state"


def td_target(
    online: nn.Module, target: nn.Module, batch: Batch, gamma: float, double: bool, bonus: Tensor | None = None
) -> Tensor:
    """Eq. 4 (with the Double DQN variant): the regression target for Q(s, a), no gradient."""
    with torch.no_grad():
        q_next_target = target(batch.next_obs)
        if double:
            best = online(batch.next_obs).argmax(-1, keepdim=True)
            q_next = q_next_target.gather(-1, best).squeeze(-1)
        else:
            q_next = q_next_target.max(-1).values
        reward = batch.reward if bonus is None else batch.reward + bonus
        return reward + gamma * (1.0 - batch.terminated) * q_next


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    targets, onlines = list(target.parameters()), list(online.parameters())
    if len(targets) != len(onlines):
        raise ValueError("target and online networks differ in their parameters")
    with torch.no_grad():  # one multi-tensor lerp: the same bits as a lerp_ per tensor, one dispatch
        torch._foreach_lerp_(targets, onlines, tau)


class Agent:
    """An ε-greedy value-based learner whose exploratory action comes from ``spec.metric``."""

    def __init__(
        self,
        method: str,
        model: nn.Module,
        feature_names: Sequence[str],
        action_names: Sequence[str],
        scenario: str,
        seed: int = 0,
        config: TrainConfig | None = None,
        intrinsic: IntrinsicModule | None = None,
        prior_info: dict[str, Any] | None = None,
    ) -> None:
        self.method, self.spec = method, method_spec(method)
        self.model, self.target = model, copy.deepcopy(model)
        self.target.requires_grad_(False)
        self.feature_names, self.action_names = tuple(feature_names), tuple(action_names)
        self.scenario, self.seed = scenario, seed
        self.config = config or scenario_config(scenario)
        self.intrinsic = intrinsic
        self.prior_info = dict(prior_info or {})
        groups: list[dict[str, Any]] = [{"params": list(model.parameters()), "lr": self.config.lr}]
        if intrinsic is not None and intrinsic.lr > 0:
            groups.append({"params": [p for p in intrinsic.parameters() if p.requires_grad], "lr": intrinsic.lr})
        # foreach: Adam's multi-tensor path, bit-identical to the per-tensor loop here (checked), fewer dispatches
        self.optimizer = torch.optim.Adam(groups, foreach=True)
        self.replay = ReplayBuffer(self.config.buffer_size, len(self.feature_names), seed)
        self.policy = AttributionGuidedPolicy(
            model,
            self.feature_names,
            self.spec.metric,
            seed,
            pick=self.spec.pick,
            perturbation=self.config.perturbation,
        )
        self.schedule = EpsilonSchedule(self.config.eps_start, self.config.eps_end, self.config.eps_decay)
        # shielded exploration: which maneuvers an exploratory step may take (the scenario's default observation
        # ranges and lanes; the training loops set the one for their env's config, ``use_env_config``)
        self.shield = shield_for(scenario) if self.spec.shield else None
        self.step_count = 0  # transitions observed (the ε schedule's t)
        self.update_count = 0

    @property
    def epsilon(self) -> float:
        return self.schedule(self.step_count)

    def act(self, obs: np.ndarray, explore: bool = True, attribution: bool = False) -> Decision:
        """Alg. 1 line by line: with probability ε the policy's exploratory action, else greedy.

        The attribution pass (two forward passes and LRP) is spent only when it decides something: on an
        exploratory step of an attribution metric, or when the caller asks for relevances
        (``attribution=True``, KAN backbones only).
        """
        epsilon = self.epsilon if explore else 0.0
        attribution = attribution and isinstance(self.model, PAEKAN)  # LRP-KAN exists for KAN backbones only
        return self.policy.decide(obs, epsilon, attribution=attribution, candidates=self.shield)

    def use_env_config(self, config: dict[str, Any] | None) -> None:
        """Shield with the supervisor of the env the agent trains in (its observation ranges, lane count)."""
        if self.shield is not None and config is not None:
            self.shield = shield_for(self.scenario, config)

    def observe(
        self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool, truncated: bool
    ) -> None:
        """Store one transition; ``next_obs`` must be the real next state (also on truncation)."""
        self.replay.add(obs, action, reward, next_obs, terminated, truncated)
        if self.intrinsic is not None:
            self.intrinsic.observe(next_obs)
        self.step_count += 1

    def learn_due(self) -> bool:
        """Whether ``learn()`` now makes an update: the buffer holds a batch and this decision is on the cycle."""
        cfg = self.config
        return len(self.replay) >= max(cfg.batch_size, cfg.learning_starts) and self.step_count % cfg.train_every == 0

    def learn(self, slots: np.ndarray | None = None, online_q: Tensor | None = None) -> dict[str, float] | None:
        """One gradient step on a replay batch, or None before the buffer holds enough (or off-cycle).

        ``slots`` are the batch's slots when drawn in advance (``overlap.plan_learn``); the update is then due.
        ``online_q`` is Q(s, a) of that batch when computed while the env stepped (``overlap.online_q``).
        """
        cfg = self.config
        if slots is None:
            if not self.learn_due():
                return None
            slots = self.replay.draw(cfg.batch_size)
        batch = self.replay.gather(slots)
        bonus, aux = self.intrinsic.bonus_and_loss(batch) if self.intrinsic is not None else (None, None)
        y = td_target(self.model, self.target, batch, cfg.gamma, self.spec.double, bonus)
        q = online_q
        if q is None:
            q = self.model(batch.obs).gather(-1, batch.action.unsqueeze(-1)).squeeze(-1)
        td_loss = F.mse_loss(q, y)  # eq. 3
        loss = td_loss
        if aux is not None:
            loss = loss + aux
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip, foreach=True)  # same bits
        self.optimizer.step()
        soft_update(self.target, self.model, cfg.tau)
        self.update_count += 1
        out = {"loss": float(td_loss.detach()), "q": float(q.detach().mean()), "grad_norm": float(grad_norm)}
        if bonus is not None:
            out["intrinsic"] = float(bonus.mean())
        if aux is not None:
            out["intrinsic_loss"] = float(aux.detach())
        return out

    # ---- persistence -------------------------------------------------------------------------------
    def state_path(self, path: Path) -> Path:
        return Path(path).with_suffix(".state.pt")

    def replay_path(self, path: Path) -> Path:
        return Path(path).with_suffix(".replay.npz")

    def save(self, path: str | os.PathLike, replay: bool = True, extra: dict[str, Any] | None = None) -> Path:
        """The policy checkpoint at ``path`` (what ``load_checkpoint`` and the decision node read), and
        beside it ``*.state.pt`` (target net, optimiser, counters, RNGs) and ``*.replay.npz`` for resuming."""
        path = Path(path)
        info = {
            "seed": self.seed,
            "step_count": self.step_count,
            "update_count": self.update_count,
            "train_config": asdict(self.config),
            "prior": self.prior_info,
            **(extra or {}),
        }
        save_checkpoint(
            path,
            self.model,
            scenario=self.scenario,
            feature_names=self.feature_names,
            action_names=self.action_names,
            method=self.method,
            extra=info,
        )
        state = {
            "format": STATE_FORMAT,
            "format_version": 1,
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "intrinsic": self.intrinsic.state_dict() if self.intrinsic is not None else {},
            "intrinsic_extra": self.intrinsic.extra_state() if self.intrinsic is not None else {},
            "step_count": self.step_count,
            "update_count": self.update_count,
            "policy_rng": rng_to_text(self.policy.rng),
            "torch_rng": torch.get_rng_state(),
        }
        atomic_torch_save(state, self.state_path(path))
        if replay:
            self.replay.save(self.replay_path(path))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, replay: bool = True) -> Agent:
        """Rebuild an agent saved by ``save`` with its optimiser, target net, counters and (if present) replay."""
        path = Path(path)
        ckpt = load_checkpoint(path)
        info = ckpt.extra
        config = TrainConfig(**info["train_config"]) if "train_config" in info else scenario_config(ckpt.scenario)
        spec = method_spec(ckpt.method)
        model = ckpt.model.train()
        seed = int(info.get("seed", 0))
        intrinsic = build_intrinsic(spec.intrinsic, model.n_features, model.n_actions, seed, config.bonus_weight)
        agent = cls(
            ckpt.method,
            model,
            ckpt.feature_names,
            ckpt.action_names,
            ckpt.scenario,
            seed,
            config,
            intrinsic,
            info.get("prior"),
        )
        state_file = agent.state_path(path)
        if state_file.exists():
            state = safe_torch_load(state_file, "agent state")
            if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
                raise CheckpointError(f"{state_file}: not an {STATE_FORMAT} file")
            agent.target.load_state_dict(state["target"])
            agent.optimizer.load_state_dict(state["optimizer"])
            if intrinsic is not None:
                intrinsic.load_state_dict(state["intrinsic"])
                intrinsic.load_extra_state(state["intrinsic_extra"])
            agent.step_count, agent.update_count = int(state["step_count"]), int(state["update_count"])
            rng_from_text(agent.policy.rng, state["policy_rng"])
            torch.set_rng_state(state["torch_rng"])
        if replay and agent.replay_path(path).exists():
            agent.replay = ReplayBuffer.load(agent.replay_path(path))
        return agent


def shield_for(scenario: str, config: dict[str, Any] | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """``Supervisor.allowed`` in enforce mode for ``scenario`` (with an env's ``config`` where given)."""
    from agrl_ros.supervisor import Supervisor

    supervisor = Supervisor(scenario, "enforce") if config is None else Supervisor.from_config(scenario, config)
    return supervisor.allowed


def _prior_importance(prior: Prior | str | os.PathLike | Tensor, feature_names: Sequence[str]) -> tuple[Tensor, dict]:
    if isinstance(prior, Tensor):
        return prior.float(), {"source": "tensor"}
    if not isinstance(prior, Prior):
        prior = load_prior(prior)
    if tuple(prior.feature_names) != tuple(feature_names):
        raise ValueError(f"prior {prior.path} was computed for other features than this scenario's")
    return prior.importance, {"source": str(prior.path), "scenario": prior.scenario}


def build_model_for(spec: MethodSpec, n_features: int, n_actions: int, gate_scale: float = 2.0) -> nn.Module:
    """The method's Q-network; ``gate_scale`` is λ of a gated PAE-KAN (``TrainConfig.gate_scale``)."""
    if spec.backbone == "kan":
        return PAEKAN(n_features, n_actions, gate=spec.gate, gate_scale=float(gate_scale))
    return MLPQNetwork(n_features, n_actions, hidden=(256, 256), dueling=spec.dueling)


def build_agent(
    method: str,
    feature_names: Sequence[str],
    action_names: Sequence[str],
    scenario: str,
    seed: int = 0,
    prior: Prior | str | os.PathLike | Tensor | None = None,
    **overrides: Any,
) -> Agent:
    """A fresh agent for ``method`` (hyperparams.METHODS) with Table 2's settings for ``scenario``.

    ``prior`` (a Prior, a prior file, or an importance tensor [F]) initialises the PAE-KAN gate (eq. 16–17);
    the methods that use it (agrl, agrl-wo-ase, agrl-cosdir, agrl-signflip, agrl-topk) require it.
    ``overrides`` replace TrainConfig fields (e.g. ``buffer_size=10_000``).
    """
    spec = method_spec(method)
    config = scenario_config(scenario, **overrides)
    torch.manual_seed(seed)
    model = build_model_for(spec, len(feature_names), len(action_names), config.gate_scale)
    prior_info: dict[str, Any] = {}
    if spec.prior:
        if prior is None:
            raise ValueError(f"method {method!r} needs a global prior: run `agrl prior` and pass --prior")
        importance, prior_info = _prior_importance(prior, feature_names)
        model.gate.init_from_importance(importance)
    elif prior is not None:
        raise ValueError(f"method {method!r} does not use a prior (only the gated AGRL variants do)")
    if config.bonus_weight is not None and spec.intrinsic is None:
        raise ValueError(f"method {method!r} has no intrinsic bonus to weight (bonus_weight: rnd, icm, simhash)")
    intrinsic = build_intrinsic(spec.intrinsic, len(feature_names), len(action_names), seed, config.bonus_weight)
    return Agent(method, model, feature_names, action_names, scenario, seed, config, intrinsic, prior_info)
