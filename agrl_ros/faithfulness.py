"""How faithful the attributions a subscriber receives are (issue 25), measured on real states.

Every measure is of the relevance vector r ∈ R^F of each state's greedy action g (the row a subscriber reads
first), for each method of ``METHODS``: the project's two rules (``attribution.RULES``), captum's
InputXGradient, IntegratedGradients (baseline 0, ``IG_STEPS`` steps) and Occlusion (one feature at a time,
baseline 0: r_i = Q_g(x) − Q_g(x with x_i = 0)), and a random order (the floor).

- **deletion**: the features in the method's order, most relevant first (signed relevance, "MoRF"), set to 0
  one at a time; D_k = Q_g(x) − Q_g(x with the first k at 0); AOPC = mean of D_k over k = 1…K. Higher = the
  ranking finds what the policy uses.
- **insertion**: from the all-zero input, the first k features put back; I_k = Q_g(x_k) − Q_g(0); AOPC as above.
- **infidelity** (captum, ``normalize=True``): E[(Iᵀr − (Q_g(x) − Q_g(x − I)))²] for I removing a random
  subset (each feature with probability ``REMOVAL_P``, set to 0). Lower = sums of relevance predict removals.
- **sensitivity_max** (captum): the largest ‖r(x̃) − r(x)‖ / ‖r(x)‖ over x̃ uniform in an L∞ ball of radius
  ``SENSITIVITY_RADIUS``. Lower = steadier.
- **zero inputs**: the share of Σ|r| that lands on inputs exactly 0 (absent vehicles, centred values) and how
  often the top-|r| feature is one, beside the share of inputs that are 0.
- **model randomisation** (Adebayo et al., 2018): Spearman correlation of r between the trained network and
  the same architecture with re-initialised weights (same greedy actions), over the inputs that are not 0 (at
  0 all methods but ``lrp`` and random give exactly 0 whatever the weights). Near 0 = the method reads the
  learned weights; near 1 = it mostly reflects the input.
- **residual** (both rules): |Q_g − Σ_i r_i − Q_g(x₀)| / |Q_g| quantiles: what the ε stabiliser absorbed.
- **exploration under each rule**: D_a (eq. 21) from each rule at s and at Table 1's perturbed s̃: the median
  of max_a D_a, how often the exploratory pick argmax_a D_a is the greedy action, and how often the two rules
  pick the same action. Exploration itself keeps the paper's rule; this says what the other would change.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agrl_ros.attribution import RULES, attribute, lrp, rule_reference
from agrl_ros.models import PAEKAN, build_model

METHODS = (*RULES, "input_x_gradient", "integrated_gradients", "occlusion", "random")
LABELS = {
    "lrp": "LRP-KAN (paper, the node's default)",
    "lrp-ref": "LRP-KAN, reference point (empty road)",
    "input_x_gradient": "captum InputXGradient",
    "integrated_gradients": "captum IntegratedGradients (32 steps, baseline 0)",
    "occlusion": "captum Occlusion (one feature, baseline 0)",
    "random": "random order",
}
IG_STEPS = 32
DELETION_STEPS = 12
REMOVAL_P = 0.25
INFIDELITY_SAMPLES = 16
SENSITIVITY_RADIUS = 0.02
SENSITIVITY_SAMPLES = 8


@dataclass
class MethodScores:
    """One method's figures over the states (means unless said otherwise)."""

    deletion_aopc: float
    deletion_first: float  # D_1: the drop from deleting the top feature alone
    insertion_aopc: float
    infidelity: float | None
    sensitivity_max: float | None  # None for the random order
    zero_abs_share: float  # share of Σ|r| on inputs that are 0
    top_is_zero: float  # share of states whose top-|r| feature is an input at 0
    randomisation_spearman: float | None  # None for the random order
    top_features: list[tuple[str, float]] = field(default_factory=list)  # most frequent top-|r| features, share
    deletion_curve: list[float] = field(default_factory=list)  # mean D_k, k = 0…K
    insertion_curve: list[float] = field(default_factory=list)  # mean I_k, k = 0…K


def explainer(model: PAEKAN, method: str, feature_names: Sequence[str], seed: int = 0) -> Callable[..., Any]:
    """``explain(states [N, F], target [N]) -> r [N, F]`` for ``method`` on ``model``; given a tuple of one
    tensor (as captum's metrics pass it) it answers with a tuple of one tensor."""
    from captum.attr import InputXGradient, IntegratedGradients, Occlusion

    if method in RULES:
        reference = rule_reference(method, feature_names)

        def explain(states: Tensor, target: Tensor) -> Tensor:
            return lrp(model, states, reference=reference)[torch.arange(len(states)), target]

    elif method == "input_x_gradient":

        def explain(states: Tensor, target: Tensor) -> Tensor:
            return InputXGradient(model).attribute(states.detach().requires_grad_(), target=target).detach()

    elif method == "integrated_gradients":

        def explain(states: Tensor, target: Tensor) -> Tensor:
            ig = IntegratedGradients(model)
            return ig.attribute(states, baselines=0.0, target=target, n_steps=IG_STEPS).detach()

    elif method == "occlusion":

        def explain(states: Tensor, target: Tensor) -> Tensor:
            occlusion = Occlusion(model)
            return occlusion.attribute(states, sliding_window_shapes=(1,), baselines=0.0, target=target).detach()

    elif method == "random":
        generator = torch.Generator().manual_seed(seed)

        def explain(states: Tensor, target: Tensor) -> Tensor:
            return torch.randn(states.shape, generator=generator, dtype=states.dtype)

    else:
        raise ValueError(f"unknown attribution method {method!r}; choose from {', '.join(METHODS)}")

    def either(states: Tensor | tuple[Tensor], target: Tensor) -> Tensor | tuple[Tensor]:
        return (explain(states[0], target),) if isinstance(states, tuple) else explain(states, target)

    return either


@torch.no_grad()
def perturbation_curve(
    model: PAEKAN, states: Tensor, relevance: Tensor, target: Tensor, steps: int, insertion: bool = False
) -> Tensor:
    """``[N, steps + 1]``: D_k (deletion) or I_k (insertion) for k = 0…steps, in relevance order (MoRF)."""
    n, n_features = states.shape
    steps = min(steps, n_features)
    order = torch.argsort(-relevance, dim=1, stable=True)[:, :steps]
    chosen = torch.zeros(n, steps + 1, n_features, dtype=torch.bool)
    rows = torch.arange(n)
    for k in range(1, steps + 1):
        chosen[:, k] = chosen[:, k - 1]
        chosen[rows, k, order[:, k - 1]] = True
    full = states.unsqueeze(1).expand(n, steps + 1, n_features)
    probes = torch.where(chosen, full, 0.0) if insertion else torch.where(chosen, 0.0, full)
    q = model(probes.reshape(-1, n_features)).reshape(n, steps + 1, -1)[rows, :, target]
    return q - q[:, :1] if insertion else q[:, :1] - q


def zero_input_figures(states: Tensor, relevance: Tensor) -> tuple[float, float]:
    """(share of Σ|r| on inputs that are 0, share of states whose top-|r| feature is an input at 0)."""
    zero = states == 0
    magnitude = relevance.abs()
    share = float((magnitude * zero).sum() / magnitude.sum().clamp_min(1e-30))
    top = magnitude.argmax(1)
    return share, float(zero[torch.arange(len(states)), top].double().mean())


def top_features(relevance: Tensor, feature_names: Sequence[str], n: int = 3) -> list[tuple[str, float]]:
    """The ``n`` features most often ranked first by |r|, with the share of states in which each is."""
    counts = torch.bincount(relevance.abs().argmax(1), minlength=len(feature_names))
    order = torch.argsort(counts, descending=True, stable=True)[:n]
    return [(feature_names[i], float(counts[i]) / len(relevance)) for i in order.tolist() if counts[i] > 0]


def average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 0…n−1 of a vector, ties sharing their average rank (Spearman's convention)."""
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + ends - 1) / 2.0)[inverse]


def mean_spearman(a: np.ndarray, b: np.ndarray, keep: np.ndarray | None = None) -> float:
    """Mean over rows of the Spearman rank correlation of ``a[n]`` and ``b[n]`` over the entries ``keep[n]``
    (all by default); rows constant in either skipped."""
    rhos = []
    for n, (x, y) in enumerate(zip(a, b, strict=True)):
        if keep is not None:
            x, y = x[keep[n]], y[keep[n]]
        rx, ry = average_ranks(x), average_ranks(y)
        if rx.std() > 0 and ry.std() > 0:
            rhos.append(float(np.corrcoef(rx, ry)[0, 1]))
    return float(np.mean(rhos)) if rhos else float("nan")


def randomised_copy(model: PAEKAN, seed: int) -> PAEKAN:
    """The same architecture with freshly initialised weights (seeded), for the randomisation check."""
    torch.manual_seed(seed)
    return build_model(model.config).eval()


def _removal(seed: int) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    generator = torch.Generator().manual_seed(seed)

    def perturb(inputs: Tensor) -> tuple[Tensor, Tensor]:  # captum's (I, x − I): a random subset set to 0
        removed = inputs * (torch.rand(inputs.shape, generator=generator) < REMOVAL_P).to(inputs.dtype)
        return removed, inputs - removed

    return perturb


def residual_quantiles(model: PAEKAN, states: Tensor, target: Tensor, feature_names: Sequence[str]) -> dict:
    """Per rule: p50 / p99 / max over states of |residual − Q_g(x₀)| / |Q_g| for the greedy action."""
    out = {}
    rows = torch.arange(len(states))
    for rule in RULES:
        reference = rule_reference(rule, feature_names)
        result = attribute(model, states, reference=reference)
        q0 = 0.0 if reference is None else model(torch.from_numpy(reference)[None]).detach()[0, target]
        share = ((result.residual[rows, target] - q0).abs() / result.q[rows, target].abs().clamp_min(1e-12)).numpy()
        out[rule] = {f"p{p}": float(np.percentile(share, p)) for p in (50, 99)} | {"max": float(share.max())}
    return out


def exploration_under_each_rule(
    model: PAEKAN, states: Tensor, target: Tensor, feature_names: Sequence[str], seed: int
) -> dict[str, Any]:
    """D_a of both rules on the same perturbed states (see the module docstring)."""
    from agrl_ros.exploration import attribution_change, perturb, perturbation_scales

    perturbed = perturb(states.numpy(), perturbation_scales(feature_names), np.random.default_rng(seed))
    out: dict[str, Any] = {}
    picks = {}
    for rule in RULES:
        reference = rule_reference(rule, feature_names)
        r = lrp(model, states, reference=reference).numpy()
        r_tilde = lrp(model, torch.from_numpy(perturbed), reference=reference).numpy()
        d_a = attribution_change(r.astype(np.float64), r_tilde.astype(np.float64))  # [N, A]
        picks[rule] = d_a.argmax(1)
        out[rule] = {
            "median_max_attribution_change": float(np.median(d_a.max(1))),
            "pick_is_greedy": float((picks[rule] == target.numpy()).mean()),
        }
    out["same_pick"] = float((picks["lrp"] == picks["lrp-ref"]).mean())
    return out


def evaluate(
    model: PAEKAN,
    states: np.ndarray,
    feature_names: Sequence[str],
    methods: Sequence[str] = METHODS,
    steps: int = DELETION_STEPS,
    seed: int = 0,
) -> dict[str, Any]:
    """Every figure of the module docstring for ``states [N, F]``; a JSON-ready dict."""
    from captum.metrics import infidelity, sensitivity_max

    torch.manual_seed(seed)  # captum's sensitivity_max draws from torch's global generator
    model = model.eval()
    x = torch.as_tensor(states, dtype=torch.float32)
    with torch.no_grad():
        target = model(x).argmax(1)
    randomised = randomised_copy(model, seed + 1)
    scores: dict[str, MethodScores] = {}
    for method in methods:
        explain = explainer(model, method, feature_names, seed)
        relevance = explain(x, target)
        deletion = perturbation_curve(model, x, relevance, target, steps)
        insertion = perturbation_curve(model, x, relevance, target, steps, insertion=True)
        zero_share, top_zero = zero_input_figures(x, relevance)
        infid = infidelity(
            model, _removal(seed), x, relevance, target=target, n_perturb_samples=INFIDELITY_SAMPLES, normalize=True
        )
        stable = sensitivity = None
        if method != "random":
            sensitivity = sensitivity_max(
                explain,
                x,
                perturb_radius=SENSITIVITY_RADIUS,
                n_perturb_samples=SENSITIVITY_SAMPLES,
                target=target,
            )
            other = explainer(randomised, method, feature_names, seed)(x, target)
            # over the inputs not at 0: there every baseline-0 method and lrp-ref give exactly 0 with any weights,
            # a tie that would read as agreement
            stable = mean_spearman(relevance.numpy(), other.numpy(), keep=(x != 0).numpy())
        scores[method] = MethodScores(
            deletion_aopc=float(deletion[:, 1:].mean()),
            deletion_first=float(deletion[:, 1].mean()),
            insertion_aopc=float(insertion[:, 1:].mean()),
            infidelity=float(infid.mean()),
            sensitivity_max=None if sensitivity is None else float(sensitivity.mean()),
            zero_abs_share=zero_share,
            top_is_zero=top_zero,
            randomisation_spearman=stable,
            top_features=top_features(relevance, feature_names),
            deletion_curve=[float(v) for v in deletion.mean(0)],
            insertion_curve=[float(v) for v in insertion.mean(0)],
        )
    x0 = rule_reference("lrp-ref", feature_names)
    with torch.no_grad():
        reference_q = [float(v) for v in model(torch.from_numpy(x0)[None])[0]]
    return {
        "states": len(states),
        "reference_q": reference_q,  # Q(x₀) per action: what lrp-ref's rows are measured from
        "zero_input_share": float((x == 0).double().mean()),
        "deletion_steps": min(steps, x.shape[1]),
        "methods": {method: vars(s) for method, s in scores.items()},
        "residual": residual_quantiles(model, x, target, feature_names),
        "exploration": exploration_under_each_rule(model, x, target, feature_names, seed),
    }


def markdown_table(report: dict[str, Any]) -> str:
    """The report's method figures as one markdown table (the docs' and the command's)."""

    def number(value: float | None, digits: int = 3) -> str:
        return "—" if value is None or value != value else f"{value:.{digits}f}"

    lines = [
        "| method | deletion AOPC | first deletion | insertion AOPC | infidelity | sensitivity_max "
        "| abs(R) on zero inputs | top feature a zero input | randomisation Spearman |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for method, s in report["methods"].items():
        lines.append(
            f"| {LABELS.get(method, method)} | {number(s['deletion_aopc'])} | {number(s['deletion_first'])} "
            f"| {number(s['insertion_aopc'])} | {number(s['infidelity'], 4)} | {number(s['sensitivity_max'])} "
            f"| {100 * s['zero_abs_share']:.0f} % | {100 * s['top_is_zero']:.0f} % "
            f"| {number(s['randomisation_spearman'], 2)} |"
        )
    return "\n".join(lines)


def top_feature_table(report: dict[str, Any]) -> str:
    """Which features each method most often ranks first (by |r|), as a markdown table."""
    lines = ["| method | most often the top feature (share of states) |", "| --- | --- |"]
    for method, s in report["methods"].items():
        tops = ", ".join(f"`{name}` {100 * share:.0f} %" for name, share in s["top_features"])
        lines.append(f"| {LABELS.get(method, method)} | {tops} |")
    return "\n".join(lines)


def plot_curves(report: dict[str, Any], path: str, title: str) -> None:
    """Deletion and insertion curves (mean over states) of every method, side by side, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for method, s in report["methods"].items():
        style = {"linestyle": "--"} if method == "random" else {}
        k = range(len(s["deletion_curve"]))
        axes[0].plot(k, s["deletion_curve"], marker=".", label=LABELS.get(method, method), **style)
        axes[1].plot(k, s["insertion_curve"], marker=".", **style)
    axes[0].set(xlabel="features deleted (set to 0), most relevant first", ylabel="drop of greedy Q")
    axes[1].set(xlabel="features inserted into the zero input, most relevant first", ylabel="rise of greedy Q")
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
