"""Aggregate results with the field's library: rliable (Agarwal et al. 2021) on reference-normalised scores.

A run's score on its scenario is its held-out test return (``eval.json``) normalised by the reference policies
on their own held-out episodes: 0 = ``random``, 1 = ``expert``. Per method, the scores form a matrix
[runs, scenarios]; rliable gives the IQM, mean, median and optimality gap with stratified bootstrap 95 % CIs,
the probability that one method's run beats another's (``probability_of_improvement``), and performance
profiles (the share of runs above each normalised score). Methods are compared only where they have runs on
the same scenarios; the run counts per method go with every figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations
from typing import Any

import numpy as np

from agrl_ros.report.runs import Run, label

REPS = 2000  # bootstrap resamples (rliable's default is 50,000; 2,000 keeps a report under a minute here)


def normalised_scores(
    runs: Sequence[Run], references: dict[str, dict[str, dict[str, Any]]]
) -> dict[str, dict[str, np.ndarray]]:
    """method → scenario → scores of its runs, (R − R_random) / (R_expert − R_random)."""
    out: dict[str, dict[str, list[float]]] = {}
    for run in runs:
        ref = references.get(run.scenario, {})
        if run.eval is None or "random" not in ref or "expert" not in ref:
            continue
        low = ref["random"]["metrics"]["return"]["mean"]
        high = ref["expert"]["metrics"]["return"]["mean"]
        score = (run.eval["metrics"]["return"]["mean"] - low) / (high - low)
        out.setdefault(run.method, {}).setdefault(run.scenario, []).append(score)
    return {m: {s: np.array(v) for s, v in by.items()} for m, by in out.items()}


def score_matrices(scores: dict[str, dict[str, np.ndarray]]) -> tuple[dict[str, np.ndarray], list[str]]:
    """[runs, scenarios] per method over the scenarios every method has, truncated to the fewest runs per cell
    (rliable's matrices need equal run counts per task)."""
    scenarios = sorted(set.intersection(*(set(by) for by in scores.values()))) if scores else []
    matrices = {}
    for method, by in scores.items():
        n = min(len(by[s]) for s in scenarios) if scenarios else 0
        if n:
            matrices[method] = np.stack([by[s][:n] for s in scenarios], axis=1)
    return matrices, scenarios


def aggregate(matrices: dict[str, np.ndarray], seed: int = 0) -> dict[str, Any]:
    """rliable's interval estimates of IQM, mean, median and optimality gap, and pairwise P(X > Y)."""
    from rliable import library as rly
    from rliable import metrics

    np.random.seed(seed)  # rliable's bootstrap draws from NumPy's global RNG
    functions = {
        "iqm": metrics.aggregate_iqm,
        "mean": metrics.aggregate_mean,
        "median": metrics.aggregate_median,
        "optimality_gap": metrics.aggregate_optimality_gap,
    }

    def all_four(x: np.ndarray) -> np.ndarray:
        return np.array([f(x) for f in functions.values()])

    points, intervals = rly.get_interval_estimates(matrices, all_four, reps=REPS)
    out: dict[str, Any] = {"reps": REPS, "methods": {}}
    for method in matrices:
        out["methods"][method] = {
            name: {"value": float(points[method][i]), "ci95": [float(v) for v in intervals[method][:, i]]}
            for i, name in enumerate(functions)
        } | {"runs": int(matrices[method].shape[0])}
    pairs = {f"{a},{b}": (matrices[a], matrices[b]) for a, b in combinations(matrices, 2)}
    if pairs:
        p_points, p_intervals = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=REPS)
        out["probability_of_improvement"] = {
            key: {"value": float(p_points[key]), "ci95": [float(v) for v in p_intervals[key]]} for key in pairs
        }
    return out


def markdown(result: dict[str, Any], scenarios: Sequence[str]) -> str:
    lines = [
        f"Reference-normalised held-out return (0 = random, 1 = expert) over {', '.join(scenarios)}; "
        f"stratified bootstrap 95 % CIs ({result['reps']} resamples, rliable).",
        "",
        "| method | runs | IQM | mean | median | optimality gap |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for method, stats in result["methods"].items():
        cells = [
            f"{stats[k]['value']:.3f} [{stats[k]['ci95'][0]:.3f}, {stats[k]['ci95'][1]:.3f}]"
            for k in ("iqm", "mean", "median", "optimality_gap")
        ]
        lines.append(f"| {label(method)} | {stats['runs']} | " + " | ".join(cells) + " |")
    if result.get("probability_of_improvement"):
        lines += ["", "| P(X > Y) | value [95 % CI] |", "| --- | --- |"]
        for key, p in result["probability_of_improvement"].items():
            a, b = key.split(",")
            lines.append(f"| {label(a)} > {label(b)} | {p['value']:.3f} [{p['ci95'][0]:.3f}, {p['ci95'][1]:.3f}] |")
    return "\n".join(lines)


def plot_profiles(path: str, matrices: dict[str, np.ndarray]) -> None:
    """Performance profiles: the share of runs whose normalised score exceeds τ, with bootstrap CI bands."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from rliable import library as rly
    from rliable import plot_utils

    scores = np.concatenate([m.ravel() for m in matrices.values()])
    taus = np.linspace(min(0.0, scores.min()) - 0.05, max(1.0, scores.max()) + 0.05, 81)
    profiles, cis = rly.create_performance_profile(matrices, taus, reps=REPS)
    colours = dict(zip(matrices, plt.get_cmap("tab10").colors, strict=False))
    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=cis,
        colors=colours,
        xlabel=r"normalised score $\tau$ (0 random, 1 expert)",
        ax=ax,
        labelsize="small",
        ticklabelsize="small",
    )
    handles = [Line2D([], [], color=colours[m], label=f"{label(m)} ({len(matrices[m])} runs)") for m in matrices]
    ax.legend(handles=handles, fontsize=8, loc="lower left")
    fig.savefig(path, dpi=110)
    plt.close(fig)
