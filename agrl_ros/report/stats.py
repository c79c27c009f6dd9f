"""The statistics of the report: eq. 33-34 convergence, mean ± std over seeds, and the two-group comparison."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agrl_ros.hyperparams import CONVERGENCE
from agrl_ros.report.runs import Run


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Eq. 33: R̄_e = (1/W) Σ_{i=e−W+1..e} R_i, defined from episode W on (shorter prefixes are NaN)."""
    out = np.full(len(x), np.nan)
    if len(x) >= window:
        c = np.cumsum(np.insert(np.asarray(x, dtype=np.float64), 0, 0.0))
        out[window - 1 :] = (c[window:] - c[:-window]) / window
    return out


def convergence_episode(returns: Sequence[float], window: int, threshold: float) -> int | None:
    """Eq. 34: the first episode e (1-based) with R̄_e ≥ R_th, or None if never reached."""
    avg = moving_average(np.asarray(returns, dtype=np.float64), window)
    hits = np.flatnonzero(avg >= threshold)
    return int(hits[0]) + 1 if hits.size else None


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def permutation_p(a: Sequence[float], b: Sequence[float], draws: int = 20_000, seed: int = 0) -> float:
    """Two-sided permutation test of mean(a) − mean(b): exact over all splits when there are few, else sampled."""
    from itertools import combinations
    from math import comb

    x = np.concatenate([np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)])
    n, observed = len(a), abs(np.mean(a) - np.mean(b))
    if comb(len(x), n) <= draws:
        splits = (np.array(c) for c in combinations(range(len(x)), n))
    else:
        rng = np.random.default_rng(seed)
        splits = (rng.permutation(len(x))[:n] for _ in range(draws))
    total = hits = 0
    for idx in splits:
        mask = np.zeros(len(x), dtype=bool)
        mask[idx] = True
        hits += abs(x[mask].mean() - x[~mask].mean()) >= observed - 1e-12
        total += 1
    return hits / total


def bootstrap_ci(
    a: Sequence[float], b: Sequence[float], level: float = 0.95, draws: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(a) − mean(b), resampling each group's seeds with replacement."""
    rng = np.random.default_rng(seed)
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    diffs = rng.choice(a, (draws, len(a))).mean(1) - rng.choice(b, (draws, len(b))).mean(1)
    lo, hi = np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def seed_measures(runs: Sequence[Run]) -> dict[str, tuple[list[float], int]]:
    """Per seed: convergence episodes (censored at one past the last episode; with the count) and collisions."""
    conv = CONVERGENCE[runs[0].scenario]
    reached = [convergence_episode(r.column("return"), conv.window, conv.threshold) for r in runs]
    episodes = [float(e if e is not None else len(r.rows) + 1) for r, e in zip(runs, reached, strict=True)]
    collisions = [float(r.column("collision").sum()) for r in runs]
    return {"convergence episodes": (episodes, sum(e is None for e in reached)), "training collisions": (collisions, 0)}
