"""Aggregate results with the field's library: rliable (Agarwal et al. 2021) on reference-normalised scores.

A run's score on its scenario is its held-out test return (``eval.json``) normalised by the reference policies
on their own held-out episodes: 0 = ``random``, 1 = ``expert``. Per method, the scores form a matrix
[runs, scenarios]; rliable gives the IQM, mean, median and optimality gap with stratified bootstrap 95 % CIs,
the probability that one method's run beats another's (``probability_of_improvement``), and performance
profiles (the share of runs above each normalised score). Methods are compared only where they have runs on
the same scenarios; the run counts per method go with every figure.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from itertools import combinations
from pathlib import Path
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


def collision_matrices(runs: Sequence[Run], scenarios: Sequence[str]) -> dict[str, np.ndarray]:
    """Training collisions (Table 4's measure) as rliable matrices [runs, scenarios], negated so that higher is
    better like every rliable score (P(X > Y) then reads "X's run has fewer collisions than Y's")."""
    by: dict[str, dict[str, list[float]]] = {}
    for run in runs:
        if run.scenario in scenarios:
            by.setdefault(run.method, {}).setdefault(run.scenario, []).append(-float(run.column("collision").sum()))
    out = {}
    for method, cells in by.items():
        if all(s in cells for s in scenarios):
            n = min(len(cells[s]) for s in scenarios)
            out[method] = np.stack([np.array(cells[s][:n]) for s in scenarios], axis=1)
    return out


def write_aggregate(
    runs: Sequence[Run],
    references: dict[str, dict[str, dict[str, Any]]],
    out: Path,
    focus: str | None = None,
    reps: int = REPS,
) -> str | None:
    """aggregate.json, aggregate.md and profiles.png in ``out`` for held-out return (reference-normalised) and
    training collisions; ``focus`` limits P(X > Y) to that method against each other. None without references."""
    matrices, scenarios = score_matrices(normalised_scores(runs, references))
    # one run has no spread: its bootstrap interval is a point and P(X > Y) against it is 0 or 1
    single = sorted(m for m, x in matrices.items() if x.shape[0] < 2)
    matrices = {m: x for m, x in matrices.items() if m not in single}
    if not matrices:
        return None
    result = {"scenarios": scenarios, "left_out": single, **aggregate(matrices, focus=focus, reps=reps)}
    collisions = {m: x for m, x in collision_matrices(runs, scenarios).items() if m not in single}
    result["training_collisions"] = aggregate(collisions, focus=focus, reps=reps) if collisions else {}
    (out / "aggregate.json").write_text(json.dumps(result, indent=1) + "\n")
    text = markdown(result, scenarios)
    (out / "aggregate.md").write_text(text + "\n")
    plot_profiles(str(out / "profiles.png"), matrices, reps)
    return text


def aggregate(
    matrices: dict[str, np.ndarray], seed: int = 0, focus: str | None = None, reps: int = REPS
) -> dict[str, Any]:
    """rliable's interval estimates of IQM, mean, median and optimality gap, and pairwise P(X > Y) (only ``focus``
    against each other method when given)."""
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

    points, intervals = rly.get_interval_estimates(matrices, all_four, reps=reps)
    out: dict[str, Any] = {"reps": reps, "methods": {}}
    for method in matrices:
        out["methods"][method] = {
            name: {"value": float(points[method][i]), "ci95": [float(v) for v in intervals[method][:, i]]}
            for i, name in enumerate(functions)
        } | {"runs": int(matrices[method].shape[0])}
    pairs = {
        f"{a},{b}": (matrices[a], matrices[b])
        for a, b in (
            combinations(matrices, 2) if focus not in matrices else ((focus, m) for m in matrices if m != focus)
        )
    }
    if pairs:
        p_points, p_intervals = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps)
        out["probability_of_improvement"] = {
            key: {
                "value": float(np.asarray(p_points[key]).squeeze()),
                "ci95": [float(v) for v in np.asarray(p_intervals[key]).ravel()],
            }
            for key in pairs
        }
    return out


def markdown(result: dict[str, Any], scenarios: Sequence[str]) -> str:
    lines = [
        f"Reference-normalised held-out return (0 = random, 1 = expert) over {', '.join(scenarios)}; "
        f"stratified bootstrap 95 % CIs ({result['reps']} resamples, rliable)."
        + (
            f" Left out (one run, no spread): {', '.join(label(m) for m in result['left_out'])}."
            if result.get("left_out")
            else ""
        ),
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
    collisions = result.get("training_collisions") or {}
    if collisions.get("methods"):
        lines += [
            "",
            "Training collisions (Table 4's measure), same bootstrap: IQM, mean and median over runs.",
            "",
            "| method | runs | IQM | mean | median |",
            "| --- | --- | --- | --- | --- |",
        ]
        for method, stats in collisions["methods"].items():
            cells = [  # the matrices hold −collisions (higher is better): shown as collisions again
                f"{-stats[k]['value']:.1f} [{-stats[k]['ci95'][1]:.1f}, {-stats[k]['ci95'][0]:.1f}]"
                for k in ("iqm", "mean", "median")
            ]
            lines.append(f"| {label(method)} | {stats['runs']} | " + " | ".join(cells) + " |")
        if collisions.get("probability_of_improvement"):
            lines += ["", "| P(X has fewer training collisions than Y) | value [95 % CI] |", "| --- | --- |"]
            for key, p in collisions["probability_of_improvement"].items():
                a, b = key.split(",")
                lines.append(f"| {label(a)} < {label(b)} | {p['value']:.3f} [{p['ci95'][0]:.3f}, {p['ci95'][1]:.3f}] |")
    return "\n".join(lines)


def plot_profiles(path: str, matrices: dict[str, np.ndarray], reps: int = REPS) -> None:
    """Performance profiles: the share of runs whose normalised score exceeds τ, with bootstrap CI bands."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from rliable import library as rly
    from rliable import plot_utils

    scores = np.concatenate([m.ravel() for m in matrices.values()])
    taus = np.linspace(min(0.0, scores.min()) - 0.05, max(1.0, scores.max()) + 0.05, 81)
    profiles, cis = rly.create_performance_profile(matrices, taus, reps=reps)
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
