"""Per-scenario training settings (paper Table 2), convergence settings (Table 3) and the methods of §5.

Values the paper gives are marked with their table; the rest (learning rate, ε start/end, learning
start) it leaves open, and are chosen here once for every method so the comparison stays fair.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

PERTURBATIONS = ("additive", "multiplicative")  # TrainConfig.perturbation: eq. 19, Algorithm 1 line 6


@dataclass(frozen=True)
class TrainConfig:
    episodes: int  # Table 2
    gamma: float  # Table 2
    tau: float = 0.005  # Table 2, soft target update θ' ← τθ + (1−τ)θ'
    eps_decay: float = 5e-4  # Table 2, ε_t = end + (start − end)·exp(−decay·t), t in decisions
    buffer_size: int = 1_000_000  # Table 2
    batch_size: int = 256  # Table 2
    lr: float = 5e-4  # not in the paper: Adam, same for every method
    eps_start: float = 1.0  # not in the paper
    eps_end: float = 0.05  # not in the paper
    learning_starts: int = 256  # first update once the buffer holds one batch
    train_every: int = 1  # gradient steps every this many decisions
    grad_clip: float = 10.0  # max gradient norm (keeps early KAN updates from blowing up the splines)
    # sensitivity settings (issue 20 item 4); the defaults are what every method of the paper's comparison runs
    perturbation: str = "additive"  # s̃ for D_a: eq. 19 ("additive") or Algorithm 1's N(0, σ²s²) ("multiplicative")
    gate_scale: float = 2.0  # λ of the prior-attention gate g = λ·σ(z) (eq. 6); 2 makes z = 0 the uniform g = 1
    # RND/ICM/SimHash bonus coefficient (RND's β, ICM's η, SimHash's β); None: the reference's (agrl_ros.intrinsic)
    bonus_weight: float | None = None


@dataclass(frozen=True)
class ConvergenceConfig:
    window: int  # W, Table 3
    threshold: float  # R_th, Table 3


SCENARIOS: dict[str, TrainConfig] = {
    "lane-change": TrainConfig(episodes=300, gamma=0.8, eps_decay=5e-4),
    "yielding": TrainConfig(episodes=1000, gamma=0.8, eps_decay=5e-5),
    "merging": TrainConfig(episodes=2000, gamma=0.95, eps_decay=5e-5),
}

CONVERGENCE: dict[str, ConvergenceConfig] = {
    "lane-change": ConvergenceConfig(window=30, threshold=24.0),
    "yielding": ConvergenceConfig(window=100, threshold=9.0),
    "merging": ConvergenceConfig(window=200, threshold=7.5),
}


@dataclass(frozen=True)
class MethodSpec:
    """What distinguishes one compared method from another (§5.1, §5.4)."""

    backbone: str  # "mlp" or "kan"
    dueling: bool = True  # MLP only; the KAN backbone is always dueling (eq. 2)
    double: bool = False  # Double DQN target (online argmax, target evaluation)
    gate: bool = False  # KAN only: prior-attention gate (PAE-KAN)
    prior: bool = False  # gate initialised from a global prior (eq. 16–17); False → uniform g = 1
    metric: str = "random"  # exploration: exploration.METRICS
    pick: str = "argmax"  # how D_a picks the exploratory action: exploration.PICKS (eq. 23 or the mixture)
    shield: bool = False  # exploratory picks only among the maneuvers the safety supervisor allows (issue 24)
    intrinsic: str | None = None  # "rnd", "icm", "simhash" (agrl_ros.intrinsic)
    label: str = ""


METHODS: dict[str, MethodSpec] = {
    "dqn": MethodSpec("mlp", dueling=False, label="DQN"),
    "ddqn": MethodSpec("mlp", dueling=False, double=True, label="DDQN"),
    "dueling": MethodSpec("mlp", dueling=True, label="Dueling DQN"),
    "kan-idrl": MethodSpec("kan", label="KAN-IDRL"),
    "agrl": MethodSpec("kan", gate=True, prior=True, metric="euclidean", label="AGRL"),
    "agrl-wo-pa": MethodSpec("kan", metric="euclidean", label="AGRL-w/o-PA"),
    "agrl-uniform-pa": MethodSpec("kan", gate=True, metric="euclidean", label="AGRL-UniformPA"),
    "agrl-wo-ase": MethodSpec("kan", gate=True, prior=True, label="AGRL-w/o-ASE"),
    "agrl-cosdir": MethodSpec("kan", gate=True, prior=True, metric="cosine", label="AGRL-CosDir"),
    "agrl-signflip": MethodSpec("kan", gate=True, prior=True, metric="signflip", label="AGRL-SignFlip"),
    "agrl-topk": MethodSpec("kan", gate=True, prior=True, metric="topk", label="AGRL-TopK"),
    # beyond the paper (issue 20 item 5): AGRL with the exploratory action drawn from a D_a-proportional
    # mixture with uniform instead of argmax D_a (exploration.sample_probabilities, docs/exploration.md)
    "agrl-dsample": MethodSpec("kan", gate=True, prior=True, metric="euclidean", pick="sample", label="AGRL-DSample"),
    # issue 24's shielded exploration: AGRL whose exploratory argmax D_a is taken among the maneuvers that
    # agrl_ros.supervisor allows (all of them where it allows none); greedy steps are AGRL's
    "agrl-shielded": MethodSpec("kan", gate=True, prior=True, metric="euclidean", shield=True, label="AGRL-Shielded"),
    "rnd": MethodSpec("mlp", intrinsic="rnd", label="RND"),
    "icm": MethodSpec("mlp", intrinsic="icm", label="ICM"),
    "simhash": MethodSpec("mlp", intrinsic="simhash", label="SimHash"),
}


def scenario_config(scenario: str, **overrides: Any) -> TrainConfig:
    """Table 2's settings for ``scenario`` with ``overrides`` (unknown keys are an error)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {list(SCENARIOS)}")
    known = {f.name for f in fields(TrainConfig)}
    bad = set(overrides) - known
    if bad:
        raise ValueError(f"unknown training settings {sorted(bad)}; known: {sorted(known)}")
    config = replace(SCENARIOS[scenario], **overrides)
    if config.perturbation not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {config.perturbation!r}; choose from {list(PERTURBATIONS)}")
    if not config.gate_scale > 0:
        raise ValueError(f"gate_scale must be positive, got {config.gate_scale!r}")
    if config.bonus_weight is not None and not config.bonus_weight > 0:
        raise ValueError(f"bonus_weight must be positive, got {config.bonus_weight!r}")
    return config


def method_spec(method: str) -> MethodSpec:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {list(METHODS)}")
    return METHODS[method]
