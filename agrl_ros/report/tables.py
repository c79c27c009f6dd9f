"""Markdown tables like the paper's: training (Table 4/6/7), test (Tables 8-10) and AGRL against each baseline."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from agrl_ros.hyperparams import CONVERGENCE
from agrl_ros.report.runs import Run, group
from agrl_ros.report.stats import (
    bootstrap_ci,
    convergence_episode,
    mean_std,
    minimum_detectable_effect,
    permutation_p,
    seed_measures,
    stays_above_episode,
)

TEST_COLUMNS = (
    ("return", "Avg. cumulative reward", 1.0),
    ("success", "Success rate (%)", 100.0),
    ("avg_speed", "Avg. speed (m/s)", 1.0),
    ("safety_cost", "Safety cost", 1.0),
    ("comfort_cost", "Comfort cost", 1.0),
    ("merge_cost", "Merge-speed cost", 1.0),
)


def _pm(mean: float, std: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _fmt(values: Sequence[float], scale: float = 1.0, digits: int = 2) -> str:
    m, s = mean_std([scale * v for v in values])
    return "—" if np.isnan(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


def training_table(runs: Sequence[Run], window: int | None = None, threshold: float | None = None) -> str:
    """Markdown like Table 4: training collisions and convergence episodes per method, mean ± std over seeds."""

    def settings(scenario: str) -> tuple[int, float]:
        conv = CONVERGENCE[scenario]
        return window or conv.window, threshold if threshold is not None else conv.threshold

    per_scenario = "; ".join(
        f"{s}: W {settings(s)[0]}, R_th {settings(s)[1]}" for s in dict.fromkeys(key.scenario for key in group(runs))
    )
    header = (
        "Scenario",
        "Method",
        "Seeds",
        "Episodes",
        "Decisions",
        "Training collisions",
        "Collisions / 1,000 decisions",
        "Convergence episodes",
        "Convergence decisions",
        "Reached",
        "Stays above R_th from episode",
        "Stayed",
        "Final return (last W)",
    )
    lines = [
        f"Convergence: first episode whose W-episode moving average return reaches R_th (eq. 33–34; {per_scenario}); "
        "stays above: the first episode from which it never falls below R_th again until the run ends.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for key, group_runs in group(runs).items():
        scenario = key.scenario
        w, th = settings(scenario)
        collisions = [r.column("collision").sum() for r in group_runs]
        reached = [convergence_episode(r.column("return"), w, th) for r in group_runs]
        hit = [e for e in reached if e is not None]
        stayed = [e for r in group_runs if (e := stays_above_episode(r.column("return"), w, th)) is not None]
        final = [np.nanmean(r.column("return")[-w:]) for r in group_runs]
        n_eps = "/".join(map(str, sorted({len(r.rows) for r in group_runs})))
        decisions = [r.column("total_steps")[-1] for r in group_runs]
        per_k = [1000 * c / d for c, d in zip(collisions, decisions, strict=True)]
        hit_steps = [r.column("total_steps")[e - 1] for r, e in zip(group_runs, reached, strict=True) if e is not None]
        cells = (
            scenario,
            key.title,
            len(group_runs),
            n_eps,
            _fmt(decisions, digits=0),
            _fmt(collisions, digits=1),
            _fmt(per_k, digits=1),
            _fmt(hit, digits=1) if hit else "not reached",
            _fmt(hit_steps, digits=0) if hit else "—",
            f"{len(hit)}/{len(group_runs)}",
            _fmt(stayed, digits=1) if stayed else "never",
            f"{len(stayed)}/{len(group_runs)}",
            _fmt(final),
        )
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    return "\n".join(lines) + "\n"


def comparison_table(runs: Sequence[Run], focus: str = "agrl") -> str:
    """AGRL against each baseline per scenario: convergence episodes and training collisions over seeds.

    A seed that never reaches R_th is counted at one episode past its last (a censored value, which favours
    it), and the table says how many were. The difference of means has a 95 % bootstrap interval and a
    two-sided permutation p-value (exact over the C(10, 5) = 252 splits of two 5-seed groups), and the minimum
    detectable effect: the smallest difference a two-sided test at 5 % finds with 80 % power at these seed counts
    and the pooled std (``stats.minimum_detectable_effect``). A difference below it that the test misses is not
    evidence of no difference.
    """
    lines = [
        "| Scenario | Measure | AGRL | Baseline | Baseline value | Difference (AGRL − baseline) [95 % CI] | "
        "p (permutation) | Min. detectable effect (80 % power) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups = group(runs)
    for key, mine in groups.items():
        if key.method != focus:
            continue
        scenario = key.scenario
        ours = seed_measures(mine)
        for other, theirs_runs in groups.items():
            if (other.scenario, other.label) != (scenario, key.label) or other.method == focus:
                continue
            if len(theirs_runs) < 2 or len(mine) < 2:
                continue
            theirs = seed_measures(theirs_runs)
            for name, (a, censored_a) in ours.items():
                if name not in theirs:
                    continue
                b, censored_b = theirs[name]
                lo, hi = bootstrap_ci(a, b)
                mde = minimum_detectable_effect(a, b)
                d = 2 if name == "held-out return" else 1
                note = lambda c, n: f" ({c}/{n} never reached)" if c else ""  # noqa: E731
                lines.append(
                    f"| {scenario} | {name} | {np.mean(a):.{d}f}{note(censored_a, len(a))} | {other.title} | "
                    f"{np.mean(b):.{d}f}{note(censored_b, len(b))} | {np.mean(a) - np.mean(b):+.{d}f} "
                    f"[{lo:+.{d}f}, {hi:+.{d}f}] | {permutation_p(a, b):.3f} | ±{mde:.{d}f} |"
                )
    return "\n".join(lines) + "\n" if len(lines) > 2 else "(no AGRL run with baselines to compare)\n"


def test_table(runs: Sequence[Run], references: dict[str, dict[str, dict[str, Any]]] | None = None) -> str:
    """Markdown like Tables 8–10 from each run's eval.json: the mean over seeds of each seed's test mean ± std
    (a run evaluated on another split, e.g. a validation grid's, says so in its Seeds cell).

    Reference policies (``references``) follow each scenario's methods as rows of their own: mean ± std over
    their test episodes.
    """
    lines = [
        "| Scenario | Method | Seeds | " + " | ".join(c[1] for c in TEST_COLUMNS) + " |",
        "|---|---|---|" + "---|" * len(TEST_COLUMNS),
    ]
    any_eval = False
    for key, group_runs in group(runs).items():
        evals = [r.eval for r in group_runs if r.eval is not None]
        if not evals:
            continue
        any_eval = True
        cells = [
            _fmt([e["metrics"][key]["mean"] for e in evals], scale, 3 if scale == 1.0 else 1)
            for key, _, scale in TEST_COLUMNS
        ]
        episodes, splits = evals[0]["episodes"], {e.get("split", "test") for e in evals}
        kind = "" if splits == {"test"} else f" {'/'.join(sorted(splits))}"  # a grid that chooses: validation
        lines.append(
            f"| {key.scenario} | {key.title} | {len(evals)} × {episodes}{kind} ep | " + " | ".join(cells) + " |"
        )
    for scenario, by_policy in sorted((references or {}).items()):
        for policy, ref in sorted(by_policy.items()):
            any_eval = True
            m = ref["metrics"]
            cells = [
                _pm(scale * m[key]["mean"], scale * m[key]["std"], 3 if scale == 1.0 else 1)
                for key, _, scale in TEST_COLUMNS
            ]
            lines.append(f"| {scenario} | reference: {policy} | {ref['episodes']} ep | " + " | ".join(cells) + " |")
    if not any_eval:
        return "(no eval.json in these runs: run `agrl eval --out RUN/eval.json`)\n"
    return "\n".join(lines) + "\n"
