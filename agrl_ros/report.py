"""Tables and figures of paper §5 from run directories.

- Table 4/6/7: training collisions and convergence episodes (eq. 33–34 with Table 3's W and R_th), mean ± std
  over seeds; a seed whose moving average never reaches R_th is counted apart ("reached k/n").
- Tables 8–10: greedy test metrics from each run's ``eval.json`` (``agrl eval --out``), mean ± std over seeds.
- Fig. 4-style learning curves (return, success, speed, safety and comfort cost), mean over seeds ± std.
- Fig. 9-style attribution heatmap: LRP-KAN relevance of one state, vehicles × features, one panel per action.
"""

from __future__ import annotations

import csv
import json
import warnings
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from agrl_ros.hyperparams import CONVERGENCE, METHODS

CURVES = (
    ("return", "cumulative reward"),
    ("success", "success rate"),
    ("avg_speed", "average speed [m/s]"),
    ("safety_cost", "safety cost"),
    ("comfort_cost", "comfort cost"),
)
TEST_COLUMNS = (
    ("return", "Avg. cumulative reward", 1.0),
    ("success", "Success rate (%)", 100.0),
    ("avg_speed", "Avg. speed (m/s)", 1.0),
    ("safety_cost", "Safety cost", 1.0),
    ("comfort_cost", "Comfort cost", 1.0),
    ("merge_cost", "Merge-speed cost", 1.0),
)


@dataclass
class Run:
    path: Path
    scenario: str
    method: str
    seed: int
    rows: list[dict[str, float]]
    eval: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    label: str = ""  # the source it was found under (``--label``): runs of different labels are never pooled

    @property
    def budget(self) -> tuple[int | None, int | None]:
        """(episodes, max_steps) the run was started with (run.json)."""
        episodes, max_steps = self.meta.get("episodes"), self.meta.get("max_steps")
        return (None if episodes is None else int(episodes)), (None if max_steps is None else int(max_steps))

    def column(self, key: str) -> np.ndarray:
        return np.array([r[key] for r in self.rows], dtype=np.float64)


def load_run(path: Path) -> Run:
    meta = json.loads((path / "run.json").read_text())
    with (path / "episodes.csv").open(newline="") as f:
        rows = [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()} for r in csv.DictReader(f)]
    ev = json.loads((path / "eval.json").read_text()) if (path / "eval.json").exists() else None
    return Run(path, meta["scenario"], meta["method"], int(meta["seed"]), rows, ev, meta)


class ReportError(ValueError):
    """Runs that cannot be reported together; the message names them and what to do."""


def find_runs(dirs: Sequence[str | Path], labels: Sequence[str] | None = None) -> list[Run]:
    """Every run directory (one holding run.json and episodes.csv) at or below ``dirs``.

    ``labels`` (one per dir) keeps the runs found under each dir apart from the others': they are grouped,
    tabled and plotted under their label. A run found under two dirs belongs to the first.
    """
    if labels is not None and len(labels) != len(dirs):
        raise ReportError(f"{len(labels)} labels for {len(dirs)} directories: give one label per directory")
    found: dict[Path, Run] = {}
    for i, d in enumerate(map(Path, dirs)):
        for run_json in [d / "run.json", *sorted(d.rglob("run.json"))]:
            if run_json.exists() and (run_json.parent / "episodes.csv").exists():
                run = load_run(run_json.parent)
                run.label = labels[i] if labels is not None else ""
                if run.rows:  # a run that has not finished an episode yet has nothing to report
                    found.setdefault(run_json.parent.resolve(), run)
    return list(found.values())


def _budget_text(budget: tuple[int | None, int | None]) -> str:
    episodes, max_steps = budget
    return f"{episodes} episodes" + (f" / {max_steps} decisions" if max_steps is not None else "")


def check_runs(runs: Sequence[Run]) -> None:
    """Refuse what would pool unlike runs: one (method, seed) twice, or unequal budgets within a scenario.

    Both are checked per label, so runs kept apart with ``--label`` may repeat seeds and differ in budget.
    """
    seen: dict[tuple[str, str, str, int], Run] = {}
    for run in runs:
        key = (run.label, run.scenario, run.method, run.seed)
        if key in seen:
            raise ReportError(
                f"{seen[key].path} and {run.path} are both {run.method} seed {run.seed} on {run.scenario}: "
                "report them apart (--label, one per directory) or leave one out"
            )
        seen[key] = run
    first: dict[tuple[str, str], Run] = {}
    for run in runs:
        other = first.setdefault((run.label, run.scenario), run)
        if other.budget != run.budget:
            raise ReportError(
                f"{run.scenario}: {other.path} ran {_budget_text(other.budget)}, {run.path} "
                f"{_budget_text(run.budget)}: compare equal budgets, or report them apart (--label)"
            )


def load_references(dirs: Sequence[str | Path]) -> dict[str, dict[str, dict[str, Any]]]:
    """Reference-policy eval files (``agrl headroom --out``, ``agrl eval --policy --out``): scenario → policy → eval."""
    found: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for d in map(Path, dirs):
        for path in sorted(d.glob("*.json")) if d.is_dir() else [d]:
            data = json.loads(path.read_text())
            if isinstance(data, dict) and "policy" in data and "metrics" in data:
                found[data["scenario"]][data["policy"]] = data
    return dict(found)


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


def _pm(mean: float, std: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _fmt(values: Sequence[float], scale: float = 1.0, digits: int = 2) -> str:
    m, s = mean_std([scale * v for v in values])
    return "—" if np.isnan(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


class GroupKey(NamedTuple):
    scenario: str
    method: str
    label: str = ""

    @property
    def title(self) -> str:
        """The method's name in tables and legends, with its label when it has one."""
        return f"{label(self.method)} ({self.label})" if self.label else label(self.method)


def group(runs: Sequence[Run]) -> dict[GroupKey, list[Run]]:
    """Runs of one scenario, method and label: the seeds that a table row or a curve averages over."""
    groups: dict[GroupKey, list[Run]] = defaultdict(list)
    order = list(METHODS)
    labels = list(dict.fromkeys(r.label for r in runs))
    for run in sorted(
        runs,
        key=lambda r: (
            r.scenario,
            order.index(r.method) if r.method in order else 99,
            labels.index(r.label),
            r.seed,
        ),
    ):
        groups[GroupKey(run.scenario, run.method, run.label)].append(run)
    return groups


def label(method: str) -> str:
    return METHODS[method].label if method in METHODS else method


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
        "Final return (last W)",
    )
    lines = [
        f"Convergence: first episode whose W-episode moving average return reaches R_th (eq. 33–34; {per_scenario}).",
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
            _fmt(final),
        )
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    return "\n".join(lines) + "\n"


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


def _seed_measures(runs: Sequence[Run]) -> dict[str, tuple[list[float], int]]:
    """Per seed: convergence episodes (censored at one past the last episode; with the count) and collisions."""
    conv = CONVERGENCE[runs[0].scenario]
    reached = [convergence_episode(r.column("return"), conv.window, conv.threshold) for r in runs]
    episodes = [float(e if e is not None else len(r.rows) + 1) for r, e in zip(runs, reached, strict=True)]
    collisions = [float(r.column("collision").sum()) for r in runs]
    return {"convergence episodes": (episodes, sum(e is None for e in reached)), "training collisions": (collisions, 0)}


def comparison_table(runs: Sequence[Run], focus: str = "agrl") -> str:
    """AGRL against each baseline per scenario: convergence episodes and training collisions over seeds.

    A seed that never reaches R_th is counted at one episode past its last (a censored value, which favours
    it), and the table says how many were. The difference of means has a 95 % bootstrap interval and a
    two-sided permutation p-value (exact over the C(10, 5) = 252 splits of two 5-seed groups).
    """
    lines = [
        "| Scenario | Measure | AGRL | Baseline | Baseline value | Difference (AGRL − baseline) [95 % CI] | "
        "p (permutation) |",
        "|---|---|---|---|---|---|---|",
    ]
    groups = group(runs)
    for key, mine in groups.items():
        if key.method != focus:
            continue
        scenario = key.scenario
        ours = _seed_measures(mine)
        for other, theirs_runs in groups.items():
            if (other.scenario, other.label) != (scenario, key.label) or other.method == focus:
                continue
            if len(theirs_runs) < 2 or len(mine) < 2:
                continue
            theirs = _seed_measures(theirs_runs)
            for name, (a, censored_a) in ours.items():
                b, censored_b = theirs[name]
                lo, hi = bootstrap_ci(a, b)
                note = lambda c, n: f" ({c}/{n} never reached)" if c else ""  # noqa: E731
                lines.append(
                    f"| {scenario} | {name} | {np.mean(a):.1f}{note(censored_a, len(a))} | {other.title} | "
                    f"{np.mean(b):.1f}{note(censored_b, len(b))} | {np.mean(a) - np.mean(b):+.1f} "
                    f"[{lo:+.1f}, {hi:+.1f}] | {permutation_p(a, b):.3f} |"
                )
    return "\n".join(lines) + "\n" if len(lines) > 2 else "(no AGRL run with baselines to compare)\n"


def test_table(runs: Sequence[Run], references: dict[str, dict[str, dict[str, Any]]] | None = None) -> str:
    """Markdown like Tables 8–10 from each run's eval.json: the mean over seeds of each seed's test mean ± std.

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
        episodes = evals[0]["episodes"]
        lines.append(f"| {key.scenario} | {key.title} | {len(evals)} × {episodes} ep | " + " | ".join(cells) + " |")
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


def _curve(run: Run, key: str, smooth: int, by: str, n: int, grid: np.ndarray | None) -> np.ndarray:
    y = moving_average(run.column(key), smooth)
    if by == "episode":
        return y[:n]
    # by decisions: the moving average at the end of each episode, interpolated onto a common step grid
    x, ok = run.column("total_steps"), ~np.isnan(y)
    return np.interp(grid, x[ok], y[ok], left=np.nan, right=np.nan) if ok.sum() > 1 else np.full(len(grid), np.nan)


def plot_learning_curves(
    runs: Sequence[Run],
    out: Path,
    smooth: int = 10,
    by: str = "episode",
    references: dict[str, dict[str, dict[str, Any]]] | None = None,
) -> list[Path]:
    """One PNG per scenario: panels (a)–(e) of Fig. 4, each method's mean over seeds with a ±std band.

    ``by="episode"`` is the paper's x axis; ``by="decisions"`` puts runs with equal sample budgets but
    different episode lengths side by side.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    by_scenario: dict[str, dict[GroupKey, list[Run]]] = defaultdict(dict)
    for key, group_runs in group(runs).items():
        by_scenario[key.scenario][key] = group_runs
    for scenario, methods in by_scenario.items():
        fig, axes = plt.subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3.4))
        for ax, (key, title) in zip(axes, CURVES, strict=True):
            for group_key, group_runs in methods.items():
                n = min(len(r.rows) for r in group_runs)
                if n < smooth:
                    continue
                last = min(r.column("total_steps")[-1] for r in group_runs)
                grid = np.linspace(0, last, 200) if by != "episode" else None
                x = np.arange(1, n + 1) if by == "episode" else grid
                curves = np.stack([_curve(r, key, smooth, by, n, grid) for r in group_runs])
                with warnings.catch_warnings():  # the first smooth-1 episodes have no moving average yet
                    warnings.simplefilter("ignore", RuntimeWarning)
                    m, s = np.nanmean(curves, 0), np.nanstd(curves, 0)
                ax.plot(x, m, label=f"{group_key.title} ({len(group_runs)} seeds)")
                ax.fill_between(x, m - s, m + s, alpha=0.2)
            for k, (policy, ref) in enumerate(sorted((references or {}).get(scenario, {}).items())):
                ax.axhline(ref["metrics"][key]["mean"], color=f"C{7 + k}", ls="--", lw=1, label=f"reference: {policy}")
            ax.set_title(title)
            ax.set_xlabel("episode" if by == "episode" else "decisions")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{scenario}: learning curves ({smooth}-episode moving average, mean ± std over seeds)")
        fig.tight_layout()
        path = out / f"learning_curves_{scenario}{'' if by == 'episode' else '_by_decisions'}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def state_after(checkpoint, seed: int, steps: int, env_config: dict[str, Any] | None = None) -> np.ndarray:
    """The observation after ``steps`` greedy decisions of the policy from the episode reset with ``seed``."""
    import torch

    from agrl_ros.training import make_env

    env = make_env(checkpoint.scenario, env_config)
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            with torch.no_grad():
                action = int(checkpoint.model(torch.as_tensor(obs).unsqueeze(0)).argmax())
            next_obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
            obs = next_obs
    finally:
        env.close()
    return obs


def plot_attribution_heatmap(checkpoint, state: np.ndarray, path: Path) -> Path:
    """Fig. 9: relevance r_a(s) reshaped vehicles × features, one panel per action (shared colour scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from agrl_ros.attribution import lrp

    relevance = lrp(checkpoint.model, torch.as_tensor(state, dtype=torch.float32).unsqueeze(0))[0].numpy()
    slots = list(dict.fromkeys(name.rsplit(".", 1)[0] for name in checkpoint.feature_names))
    features = list(dict.fromkeys(name.rsplit(".", 1)[1] for name in checkpoint.feature_names))
    grid = relevance.reshape(len(checkpoint.action_names), len(slots), len(features))
    with torch.no_grad():
        q = checkpoint.model(torch.as_tensor(state).unsqueeze(0))[0].numpy()
    vmax = float(np.abs(grid).max()) or 1.0
    fig, axes = plt.subplots(1, len(checkpoint.action_names), figsize=(3.6 * len(checkpoint.action_names), 3.6))
    for a, ax in enumerate(np.atleast_1d(axes)):
        image = ax.imshow(grid[a], cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        ax.set_xticks(range(len(features)), features, rotation=45)
        ax.set_yticks(range(len(slots)), slots if a == 0 else [""] * len(slots))
        ax.set_title(f"{checkpoint.action_names[a]} (Q = {q[a]:.2f})")
        for i in range(len(slots)):
            for j in range(len(features)):
                ax.text(j, i, f"{grid[a, i, j]:.2f}", ha="center", va="center", fontsize=6)
    fig.colorbar(image, ax=axes, shrink=0.8, label="LRP-KAN relevance")
    fig.suptitle(f"{checkpoint.method} on {checkpoint.scenario}: attribution per action")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
