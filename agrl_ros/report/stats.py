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


def stays_above_episode(returns: Sequence[float], window: int, threshold: float) -> int | None:
    """The first episode e (1-based) from which the moving average (eq. 33) never falls below R_th again, to the
    end of the run; None if it ends below. A stricter criterion than eq. 34's first crossing: a run that
    reaches R_th once and falls back is not counted as converged there."""
    avg = moving_average(np.asarray(returns, dtype=np.float64), window)
    if not avg.size or not avg[-1] >= threshold:
        return None
    below = np.flatnonzero(~(avg >= threshold))  # NaN (before episode W) counts as below
    return int(below[-1]) + 2 if below.size else 1


def minimum_detectable_effect(a: Sequence[float], b: Sequence[float], alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest difference of means that a two-sided two-sample test at level ``alpha`` detects with
    ``power``, at these seed counts and their pooled standard deviation: (t_{1-α/2} + t_{power})·s·√(1/n_a + 1/n_b)
    with n_a + n_b − 2 degrees of freedom (the normal approximation with t quantiles)."""
    from scipy import stats

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    dof = len(a) + len(b) - 2
    if dof < 1:
        return float("nan")
    pooled = np.sqrt(((len(a) - 1) * a.var(ddof=1) + (len(b) - 1) * b.var(ddof=1)) / dof)
    factor = stats.t.ppf(1 - alpha / 2, dof) + stats.t.ppf(power, dof)
    return float(factor * pooled * np.sqrt(1 / len(a) + 1 / len(b)))


def mean_ci(values: np.ndarray, level: float = 0.95, draws: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap interval of the mean over seeds (axis 0), per column; NaNs are left out of each mean."""
    import warnings

    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.shape[0], (draws, values.shape[0]))
    with warnings.catch_warnings():  # a column with no value yet (before the first moving average) is NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        means = np.nanmean(values[idx], axis=1)
        lo, hi = np.nanquantile(means, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return lo, hi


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
    """Per seed: convergence episodes (censored at one past the last episode; with the count), training collisions
    and, where every run has its eval.json, the held-out test return."""
    conv = CONVERGENCE[runs[0].scenario]
    reached = [convergence_episode(r.column("return"), conv.window, conv.threshold) for r in runs]
    episodes = [float(e if e is not None else len(r.rows) + 1) for r, e in zip(runs, reached, strict=True)]
    collisions = [float(r.column("collision").sum()) for r in runs]
    out = {"convergence episodes": (episodes, sum(e is None for e in reached)), "training collisions": (collisions, 0)}
    if all(r.eval is not None for r in runs):
        out["held-out return"] = ([float(r.eval["metrics"]["return"]["mean"]) for r in runs], 0)
    return out
