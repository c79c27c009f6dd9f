"""Attribution-sensitivity-guided exploration (paper §3.2.3, Algorithm 1, eq. 19–24).

On an exploratory step (probability ε) the agent takes the action whose LRP-KAN attribution moves most
when the state is perturbed a little, instead of a random one. ``metric`` chooses how "moves most" is
measured: ``euclidean`` is AGRL's D_a (eq. 21); ``cosine``, ``signflip`` and ``topk`` are the §5.4.2
ablations; ``random`` is ordinary ε-greedy (KAN-IDRL, the DQN family, AGRL without ASE).

``pick`` chooses how D_a becomes the exploratory action: ``argmax`` is eq. 23 (AGRL and its ablations);
``sample`` is this project's rule (method ``agrl-dsample``, docs/exploration.md), fixed before any run:

    p_a = (1 − β)·D_a / Σ_b D_b + β / |A|,   β = ``SAMPLE_UNIFORM_SHARE`` = 0.5   (uniform where Σ_b D_b = 0)

It keeps AGRL's idea (a larger D_a, a likelier pick; the order of the actions by p is the order by D_a)
but cannot collapse onto one action: every action keeps at least β/|A| (1/6 of the exploratory picks with
3 actions, 1/10 with 5) and none gets more than 1 − β + β/|A|, whatever the scale of D.

``perturbation`` chooses s̃: ``additive`` is eq. 19–20, s̃ = clip(s + N(0, σ_i²), −1, 1) (every method);
``multiplicative`` is Algorithm 1 line 6, s̃ = clip(s + N(0, σ_i² s_i²), −1, 1), with Table 1's σ_i (a
sensitivity check, issue 20 item 4). Both draw the same standard-normal numbers, so the random stream and
every greedy decision are the same under either.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from agrl_ros.attribution import RULES, rule_reference
from agrl_ros.hyperparams import PERTURBATIONS
from agrl_ros.inference import DecisionArrays, make_engine
from agrl_ros.models import PAEKAN

# Table 1: standard deviation of the Gaussian perturbation per feature type, in normalised units.
# Eq. 19 (additive N(0, σ_i²)) is used, not Algorithm 1's N(0, σ² s²): eq. 19–20 and Table 1 are explicit.
PERTURBATION_SIGMA = {"presence": 0.0, "x": 0.03, "y": 0.03, "vx": 0.02, "vy": 0.02, "ax": 0.01}
METRICS = ("euclidean", "cosine", "signflip", "topk", "random")
PICKS = ("argmax", "sample")  # eq. 23; this project's D_a-proportional mixture with uniform
SAMPLE_UNIFORM_SHARE = 0.5  # β of the ``sample`` pick, fixed before its runs (docs/exploration.md)
TOP_K = 5  # §5.5 compares top-5 feature sets


def perturbation_scales(feature_names: Sequence[str]) -> np.ndarray:
    """σ_i for each feature from its name's suffix (``left_leader.vx`` → 0.02)."""
    try:
        return np.array([PERTURBATION_SIGMA[name.rsplit(".", 1)[-1]] for name in feature_names], dtype=np.float32)
    except KeyError as err:
        known = list(PERTURBATION_SIGMA)
        raise ValueError(f"no perturbation scale for feature type {err.args[0]!r}; known: {known}") from None


def perturb(states: np.ndarray, sigma: np.ndarray, rng: np.random.Generator, form: str = "additive") -> np.ndarray:
    """Eq. 19–20: s̃ = clip(s + N(0, σ²), −1, 1) (``form="multiplicative"``: Algorithm 1's N(0, σ² s²));
    features with σ = 0 (presence) are returned unchanged."""
    return perturb_with(states, rng.standard_normal(states.shape, dtype=np.float32), sigma, form)


def perturbation_noise(states: np.ndarray, noise: np.ndarray, form: str) -> np.ndarray:
    """The standard-normal draws in the units that s̃ = clip(s + noise·σ, −1, 1) takes: as drawn for eq. 19,
    times s (float32) for Algorithm 1's N(0, σ² s²). The fused kernel is given this, so both paths form s̃
    with the same float32 operations in the same order."""
    if form == "additive":
        return noise
    if form == "multiplicative":
        return noise * states
    raise ValueError(f"unknown perturbation {form!r}; choose from {PERTURBATIONS}")


def perturb_with(states: np.ndarray, noise: np.ndarray, sigma: np.ndarray, form: str = "additive") -> np.ndarray:
    """``perturb`` with its standard-normal draws given (the fused kernel forms the same s̃ from them)."""
    return np.clip(states + perturbation_noise(states, noise, form) * sigma, -1.0, 1.0)


def attribution_change(r: np.ndarray, r_tilde: np.ndarray, metric: str = "euclidean", k: int = TOP_K) -> np.ndarray:
    """D_a for every action from attributions ``[B, A, F]`` at s and s̃ → ``[B, A]`` (larger = more sensitive).

    euclidean: ‖r − r̃‖₂ (eq. 21). cosine: 1 − cos(r, r̃). signflip: share of features whose relevance
    changes sign. topk: share of the k most relevant features (by |r|) that leave the top-k set.
    """
    if metric == "euclidean":
        return np.sqrt(np.square(r - r_tilde).sum(-1))
    if metric == "cosine":
        norms = np.sqrt(np.square(r).sum(-1) * np.square(r_tilde).sum(-1))
        return 1.0 - (r * r_tilde).sum(-1) / np.maximum(norms, 1e-12)
    if metric == "signflip":
        return (np.sign(r) != np.sign(r_tilde)).mean(-1)
    if metric == "topk":
        k = min(k, r.shape[-1])
        top = np.argsort(-np.abs(r), -1, kind="stable")[..., :k]
        top_tilde = np.argsort(-np.abs(r_tilde), -1, kind="stable")[..., :k]
        kept = (top[..., :, None] == top_tilde[..., None, :]).any(-1).sum(-1)
        return 1.0 - kept / k
    raise ValueError(f"unknown attribution-change metric {metric!r}; choose from {METRICS[:-1]}")


@dataclass(frozen=True)
class EpsilonSchedule:
    """ε_t = end + (start − end)·exp(−decay·t), t counting decisions (Table 2's exploration decay rate)."""

    start: float = 1.0
    end: float = 0.05
    decay: float = 5e-4

    def __call__(self, step: int) -> float:
        return self.end + (self.start - self.end) * math.exp(-self.decay * step)


def argmax_random_ties(values: np.ndarray, rng: np.random.Generator) -> int:
    """argmax with ties broken uniformly: the discrete metrics (signflip, topk) tie often, and always taking
    the first would bias exploration towards action 0."""
    values = np.asarray(values)
    # np.flatnonzero(values >= values.max() - 1e-12) on Python floats (a few values: ~4x cheaper); the
    # threshold stays in the values' own precision (a float32 max minus 1e-12 rounds back to float32)
    listed = values.ravel().tolist()
    threshold = float(values.dtype.type(max(listed)) - 1e-12)
    best = [i for i, v in enumerate(listed) if v >= threshold]
    return best[0] if len(best) == 1 else int(rng.choice(best))


def argmax_among(values: np.ndarray, allowed: np.ndarray, rng: np.random.Generator) -> int:
    """``argmax_random_ties`` over the actions ``allowed`` (bool [A]) marks, or over all of them where it marks
    none: the exploratory pick of shielded exploration."""
    allowed = np.asarray(allowed, dtype=bool)
    if not allowed.any() or allowed.all():
        return argmax_random_ties(values, rng)
    return argmax_random_ties(np.where(allowed, np.asarray(values, dtype=np.float64), -np.inf), rng)


def sample_probabilities(values: np.ndarray, uniform_share: float = SAMPLE_UNIFORM_SHARE) -> np.ndarray:
    """The ``sample`` pick's p_a = (1 − β)·D_a / Σ_b D_b + β/|A| (float64; uniform where Σ_b D_b is 0)."""
    d = np.asarray(values, dtype=np.float64).ravel()
    total = d.sum()
    uniform = np.full(d.size, 1.0 / d.size)
    if not total > 0.0:  # every D_a is 0 (or not finite): nothing to prefer
        return uniform
    return (1.0 - uniform_share) * (d / total) + uniform_share * uniform


def sample_by_sensitivity(values: np.ndarray, rng: np.random.Generator) -> int:
    """One action drawn from ``sample_probabilities(values)``: one uniform draw u, the first a whose
    cumulative probability exceeds u (``Generator.choice(p=...)``'s inverse-CDF rule, one draw per pick)."""
    cumulative = np.cumsum(sample_probabilities(values))
    u = rng.random() * cumulative[-1]
    return int(min(np.searchsorted(cumulative, u, side="right"), cumulative.size - 1))


@dataclass
class Decision:
    """One decision and everything behind it (what the decision node publishes).

    Where computed, ``relevance.sum(-1) + residual == q`` (float64 sums; see ``agrl_ros.attribution``)."""

    action: int
    explored: bool
    epsilon: float
    q: np.ndarray  # [A]
    relevance: np.ndarray | None  # [A, F] at s (None when not computed)
    relevance_perturbed: np.ndarray | None  # [A, F] at s̃
    attribution_change: np.ndarray | None  # D_a, [A]
    residual: np.ndarray | None = None  # [A]: Q_a − Σ_i relevance_ai, what the ε stabiliser absorbed

    @property
    def sensitivity(self) -> np.ndarray | None:
        """The old name of ``attribution_change`` (D_a), kept for readers written against it."""
        return self.attribution_change


class AttributionGuidedPolicy:
    """Algorithm 1's action selection for a PAE-KAN (or KAN-IDRL) Q-network.

    ``decide`` does one pass: the forward pass and LRP-KAN for s and s̃ and D_a for all actions, in one call
    of the fused kernel (``agrl_ros.kernel``), or on the NumPy path as one batch of 2 followed by D_a where
    the kernel is off. The noise for s̃ is drawn here either way, so both paths draw alike. Seeded: the same
    seed and the same states give the same decisions. Any Q-network with ``n_features`` works with
    ``metric="random"`` and ``attribution=False`` (the MLP baselines).

    ``attribution``: the rule of the relevance a Decision carries (``attribution.RULES``): the paper's ``lrp``,
    or ``lrp-ref`` against the empty road. D_a, and so exploration, always uses the paper's rule.
    """

    def __init__(
        self,
        model: PAEKAN,
        feature_names: Sequence[str],
        metric: str = "euclidean",
        seed: int = 0,
        attribution: str = "lrp",
        pick: str = "argmax",
        perturbation: str = "additive",
    ) -> None:
        if metric not in METRICS:
            raise ValueError(f"unknown exploration metric {metric!r}; choose from {METRICS}")
        if attribution not in RULES:
            raise ValueError(f"unknown attribution rule {attribution!r}; choose from {RULES}")
        if pick not in PICKS or perturbation not in PERTURBATIONS:
            raise ValueError(f"pick {pick!r} / perturbation {perturbation!r}: choose from {PICKS} / {PERTURBATIONS}")
        self.model, self.metric, self.attribution = model, metric, attribution
        self.pick, self.perturbation = pick, perturbation
        self.reference = rule_reference(attribution, feature_names)  # None for the paper's rule
        self.sigma = perturbation_scales(feature_names)
        if len(self.sigma) != model.n_features:
            raise ValueError(f"{len(self.sigma)} feature names for a model of {model.n_features} inputs")
        self.rng = np.random.default_rng(seed)
        self.engine = make_engine(model) if isinstance(model, PAEKAN) else None

    def q_values(self, state: np.ndarray) -> np.ndarray:
        """Q-values ``[A]`` of one state: the per-step engine for KAN models (``make_engine``), torch for the MLPs."""
        state = np.asarray(state, dtype=np.float32).reshape(1, -1)
        if self.engine is not None:
            return self.engine.q_values(state)[0]
        with torch.inference_mode():
            return self.model(torch.from_numpy(state))[0].numpy()

    def attributions(self, states: np.ndarray) -> DecisionArrays:
        """For states ``[B, F]``: Q ``[B, A]``, r(s) and r(s̃) ``[B, A, F]``, D ``[B, A]`` (euclidean unless
        the policy's metric is one of the other attribution metrics) and the residual at s ``[B, A]``."""
        if self.engine is None:
            raise TypeError(f"attribution needs a PAE-KAN / KAN-IDRL model, not {type(self.model).__name__}")
        metric = "euclidean" if self.metric == "random" else self.metric
        noise = self.rng.standard_normal(states.shape, dtype=np.float32)  # what perturb draws, in its order
        fused = getattr(self.engine, "decision", None)
        if fused is not None:
            noise = perturbation_noise(states, noise, self.perturbation)  # the additive form: the draws as they are
            return fused(states, noise, self.sigma, metric, TOP_K, self.reference)
        batch = states.shape[0]
        perturbed = perturb_with(states, noise, self.sigma, self.perturbation)
        both = np.concatenate([states, perturbed]).astype(np.float32, copy=False)
        out = self.engine(both)
        r, r_tilde = out.relevance[:batch], out.relevance[batch:]
        explained = out if self.reference is None else self.engine(both[:batch], self.reference)
        return DecisionArrays(
            q=out.q[:batch],
            relevance=explained.relevance[:batch],
            relevance_perturbed=r_tilde,
            attribution_change=attribution_change(r, r_tilde, metric),
            residual=explained.residual[:batch],
        )

    def decide(
        self,
        state: np.ndarray,
        epsilon: float,
        attribution: bool = True,
        on_action: Callable[[int, bool], None] | None = None,
        candidates: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> Decision:
        """Eq. 24 / Alg. 1: greedy with probability 1 − ε, else argmax_a D_a (a uniform action for ``random``,
        a draw from ``sample_probabilities(D)`` for ``pick="sample"``).

        This is the one ε-greedy decision: training (``Agent.act``) and the decision node both call it.
        ``attribution=False``: LRP only where it decides the action (an exploratory step of an attribution
        metric); a greedy step is then one forward pass and its relevances are None.
        ``on_action(action, explored)`` is called once, as soon as the action is known: on a greedy step
        that is after a forward pass of s without LRP, before the attribution pass, so a caller that acts
        on the action (the decision node's maneuver) does not wait for the attributions. The random draws,
        and so the decisions, are the same with or without it, and with or without ``attribution``.
        ``candidates(state) -> bool[A]``, if given, is asked on exploratory steps only and limits the exploratory
        argmax D_a pick (an attribution metric's, ``pick="argmax"``) to the actions it allows, or leaves all of
        them where it allows none (shielded exploration, method ``agrl-shielded``:
        ``agrl_ros.supervisor.Supervisor.allowed``); it draws nothing from the policy's RNG.
        """
        explore = bool(self.rng.random() < epsilon)
        state = np.asarray(state, dtype=np.float32).reshape(1, -1)
        q_early = None
        if on_action is not None and not explore:
            q_early = self.q_values(state)
            on_action(int(q_early.argmax()), False)
        if not attribution and (not explore or self.metric == "random"):
            q = self.q_values(state) if q_early is None else q_early
            decision = Decision(-1, explore, float(epsilon), q, None, None, None, None)
            # draw the perturbation anyway: the random stream, and so every later decision, must not depend on
            # whether relevances were wanted (training skips them, the decision node publishes them)
            self.rng.standard_normal(state.shape, dtype=np.float32)
        else:
            arrays = self.attributions(state)
            q, residual = arrays.q[0], arrays.residual[0]
            if q_early is not None:  # keep the Q-values the early action was taken on, and the residual true to them
                q, residual = q_early, residual + (q_early - q)
            decision = Decision(
                -1,
                explore,
                float(epsilon),
                q,
                arrays.relevance[0],
                arrays.relevance_perturbed[0],
                arrays.attribution_change[0],
                residual,
            )
        if not explore:
            decision.action = int(q.argmax())
        elif self.metric == "random":
            decision.action = int(self.rng.integers(len(q)))
        elif self.pick == "sample":
            decision.action = sample_by_sensitivity(decision.attribution_change, self.rng)
        elif candidates is not None:
            decision.action = argmax_among(decision.attribution_change, candidates(state[0]), self.rng)
        else:
            decision.action = argmax_random_ties(decision.attribution_change, self.rng)
        if on_action is not None and explore:
            on_action(decision.action, True)
        return decision
