"""Figures like the paper's: learning curves (Fig. 4) and the attribution heatmap (Fig. 9), with matplotlib."""

from __future__ import annotations

import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agrl_ros.report.runs import GroupKey, Run, group
from agrl_ros.report.stats import moving_average

CURVES = (
    ("return", "cumulative reward"),
    ("success", "success rate"),
    ("avg_speed", "average speed [m/s]"),
    ("safety_cost", "safety cost"),
    ("comfort_cost", "comfort cost"),
)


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
