"""Figures like the paper's: learning curves (Fig. 4) and the attribution heatmap (Fig. 9), with matplotlib."""

from __future__ import annotations

import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agrl_ros.report.runs import GroupKey, Run, group
from agrl_ros.report.stats import mean_ci, moving_average

CURVES = (
    ("return", "cumulative reward"),
    ("success", "success rate"),
    ("avg_speed", "average speed [m/s]"),
    ("safety_cost", "safety cost"),
    ("comfort_cost", "comfort cost"),
    ("merge_cost", "merge-speed cost"),
)
# Eq. 32's merge-speed cost is the yielding scenario's (the ramp vehicle's speed, Fig. 5 (c)); the scenarios charge
# it nowhere else (docs/scenarios.md), so merging's curves, like the paper's Fig. 6, have no such panel
MERGE_SCENARIOS = ("yielding",)
# What a metric can be: a mean ± std band is clipped to it (a cost or a speed is never negative, a rate is in [0, 1])
BOUNDS = {"success": (0.0, 1.0), "avg_speed": (0.0, None), "return": (None, None)}
COLUMNS = 3  # panels per row: six panels in a 3 × 2 grid fit a README's width (≈ 900 px) with legible text


def curves_of(scenario: str) -> tuple[tuple[str, str], ...]:
    """The learning-curve panels of a scenario: every test metric of the paper (the merge cost only with a merge)."""
    return tuple(c for c in CURVES if c[0] != "merge_cost" or scenario in MERGE_SCENARIOS)


SPREADS = {"std": "mean ± std over seeds", "ci": "mean over seeds, 95 % bootstrap CI"}


def band(mean: np.ndarray, std: np.ndarray, key: str) -> tuple[np.ndarray, np.ndarray]:
    """mean ± std, clipped to what the metric can be (costs at 0 from below)."""
    return clip_band(mean - std, mean + std, key)


def clip_band(low: np.ndarray, high: np.ndarray, key: str) -> tuple[np.ndarray, np.ndarray]:
    """A band clipped to what the metric ``key`` can be (costs and speeds at 0 from below, rates to [0, 1])."""
    floor, ceiling = BOUNDS.get(key, (0.0, None))
    return np.clip(low, floor, ceiling), np.clip(high, floor, ceiling)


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
    """One PNG per scenario (``learning_curves_figure``); ``by="decisions"`` names them ``..._by_decisions.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    by_scenario: dict[str, dict[GroupKey, list[Run]]] = defaultdict(dict)
    for key, group_runs in group(runs).items():
        by_scenario[key.scenario][key] = group_runs
    for scenario, methods in by_scenario.items():
        fig = learning_curves_figure(scenario, methods, smooth, by, (references or {}).get(scenario, {}))
        path = out / f"learning_curves_{scenario}{'' if by == 'episode' else '_by_decisions'}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def learning_curves_figure(
    scenario: str,
    methods: dict[GroupKey, list[Run]],
    smooth: int = 10,
    by: str = "episode",
    references: dict[str, dict[str, Any]] | None = None,
    spread: str = "std",
    heading: str | None = None,
    colours: dict[GroupKey, int] | None = None,
    note: str = "",
) -> Any:
    """The panels of Fig. 4-6 for one scenario in a grid, each method's mean over seeds with a band.

    ``by="episode"`` is the paper's x axis; ``by="decisions"`` puts runs with equal sample budgets but
    different episode lengths side by side. ``spread``: ``std`` (± std over seeds) or ``ci`` (a 95 % bootstrap
    interval of the mean over seeds); either band is clipped to what the metric can be. One legend below the
    grid serves every panel; ``colours`` (group → matplotlib colour index) keeps a method's colour across figures;
    ``note`` is a second title line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = curves_of(scenario)
    rows = -(-len(curves) // COLUMNS)
    fig, axes = plt.subplots(rows, COLUMNS, figsize=(9.0, 2.5 * rows + 1.1), squeeze=False, layout="constrained")
    for ax in axes.flat[len(curves) :]:
        ax.set_visible(False)
    x_label = "episode" if by == "episode" else "decisions"
    for i, (ax, (key, title)) in enumerate(zip(axes.flat, curves, strict=False)):
        for k, (group_key, group_runs) in enumerate(methods.items()):
            colour = (colours or {}).get(group_key, k)
            n = min(len(r.rows) for r in group_runs)
            if n < smooth:
                continue
            last = min(r.column("total_steps")[-1] for r in group_runs)
            grid = np.linspace(0, last, 200) if by != "episode" else None
            x = np.arange(1, n + 1) if by == "episode" else grid
            values = np.stack([_curve(r, key, smooth, by, n, grid) for r in group_runs])
            with warnings.catch_warnings():  # the first smooth-1 episodes have no moving average yet
                warnings.simplefilter("ignore", RuntimeWarning)
                m, s = np.nanmean(values, 0), np.nanstd(values, 0)
            low, high = band(m, s, key) if spread == "std" else clip_band(*mean_ci(values), key)
            ax.plot(x, m, color=f"C{colour}", lw=1.2, label=f"{group_key.title} ({len(group_runs)} seeds)")
            ax.fill_between(x, low, high, color=f"C{colour}", alpha=0.2, lw=0)
        for k, (policy, ref) in enumerate(sorted((references or {}).items())):
            ax.axhline(ref["metrics"][key]["mean"], color=f"C{7 + k}", ls="--", lw=1, label=f"reference: {policy}")
        ax.set_title(title, fontsize=10)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if i + COLUMNS >= len(curves):  # no panel below this one
            ax.set_xlabel(x_label, fontsize=9)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    title = f"{heading or scenario}: {smooth}-episode moving average, {SPREADS[spread]}"
    fig.suptitle(title + (f"\n{note}" if note else ""), fontsize=11)
    return fig


def relevance_colour_bar(fig: Any, ax: Any, label: str = "LRP-KAN relevance") -> None:
    """The relevance colour scale of every figure and viewer (``agrl_ros.viewers``: fixed signed log), drawn in
    ``ax`` with ticks in relevance, so a colour means the same relevance in Fig. 9, the viewer and ``agrl render``."""
    from matplotlib.colors import ListedColormap

    from agrl_ros.viewers import RELEVANCE_BOUND, colours, scale

    cmap = ListedColormap(colours(np.linspace(-1.0, 1.0, 256)) / 255.0)
    ax.imshow(np.linspace(-1.0, 1.0, 256)[None, :], cmap=cmap, aspect="auto", extent=(-1, 1, 0, 1))
    ticks = [-RELEVANCE_BOUND, -1.0, -0.1, -0.01, 0.0, 0.01, 0.1, 1.0, RELEVANCE_BOUND]
    ax.set_xticks([float(scale(t)) for t in ticks], [f"{t:g}" for t in ticks], fontsize=8)
    ax.set_yticks([])
    ax.set_xlabel(f"{label} (fixed signed-log scale: red raises Q, blue lowers it)", fontsize=9)


def plot_attribution_heatmap(checkpoint, state: np.ndarray, path: Path) -> Path:
    """Write ``heatmap_figure`` to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = heatmap_figure(checkpoint, state)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def heatmap_figure(checkpoint, state: np.ndarray) -> Any:
    """Fig. 9: relevance r_a(s) reshaped vehicles × features, one panel per action, in the viewers' colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from agrl_ros.attribution import lrp
    from agrl_ros.viewers import relevance_colour

    relevance = lrp(checkpoint.model, torch.as_tensor(state, dtype=torch.float32).unsqueeze(0))[0].numpy()
    slots = list(dict.fromkeys(name.rsplit(".", 1)[0] for name in checkpoint.feature_names))
    features = list(dict.fromkeys(name.rsplit(".", 1)[1] for name in checkpoint.feature_names))
    grid = relevance.reshape(len(checkpoint.action_names), len(slots), len(features))
    with torch.no_grad():
        q = checkpoint.model(torch.as_tensor(state).unsqueeze(0))[0].numpy()
    n_actions = len(checkpoint.action_names)
    fig = plt.figure(figsize=(3.0 * n_actions + 1.2, 4.2), layout="constrained")
    panels = fig.add_gridspec(2, n_actions, height_ratios=(1, 0.07))
    for a in range(n_actions):
        ax = fig.add_subplot(panels[0, a])
        ax.imshow(relevance_colour(grid[a]), interpolation="nearest")
        ax.set_xticks(range(len(features)), features, rotation=45, fontsize=8)
        ax.set_yticks(range(len(slots)), slots if a == 0 else [""] * len(slots), fontsize=8)
        ax.set_title(f"{checkpoint.action_names[a]} (Q = {q[a]:.2f})", fontsize=10)
        for i in range(len(slots)):
            for j in range(len(features)):
                ax.text(j, i, f"{grid[a, i, j]:.2f}", ha="center", va="center", fontsize=6)
    relevance_colour_bar(fig, fig.add_subplot(panels[1, :]))
    fig.suptitle(f"{checkpoint.method} on {checkpoint.scenario}: attribution per action", fontsize=11)
    return fig
