"""§5.4's figures: Fig. 7 (component ablation) and Fig. 8 (exploration-signal ablation), and their summary.

Fig. 7 compares AGRL with KAN-IDRL, AGRL-w/o-PA, AGRL-UniformPA and AGRL-w/o-ASE; Fig. 8 AGRL with AGRL-CosDir,
-SignFlip, -TopK and AGRL-w/o-ASE (the paper's five methods each). Both are learning curves of every test metric
with a 95 % bootstrap interval of the mean over seeds. The summary figure puts the paper's Table 4 measure
(training collisions) beside the held-out test return, one dot per seed with the mean and its 95 % interval. A
figure is drawn from the methods present; the ones missing are named in its title and in the report's coverage.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agrl_ros.report.runs import GroupKey, Run, group, label
from agrl_ros.report.stats import mean_ci

FIGURES = {
    "fig7_component_ablation": (
        "Fig. 7 (components)",
        ("agrl", "kan-idrl", "agrl-wo-pa", "agrl-uniform-pa", "agrl-wo-ase"),
    ),
    "fig8_signal_ablation": (
        "Fig. 8 (exploration signal)",
        ("agrl", "agrl-cosdir", "agrl-signflip", "agrl-topk", "agrl-wo-ase"),
    ),
}
ORDER = (
    "agrl",
    "kan-idrl",
    "agrl-wo-pa",
    "agrl-uniform-pa",
    "agrl-wo-ase",
    "agrl-cosdir",
    "agrl-signflip",
    "agrl-topk",
)
ABLATIONS = frozenset(ORDER) - {"agrl", "kan-idrl"}  # without one of these, runs are a main comparison, no ablation


def colours(groups: Sequence[GroupKey]) -> dict[GroupKey, int]:
    """One colour per method in every §5.4 figure (AGRL is C0 in Fig. 7 and in Fig. 8)."""
    return {key: ORDER.index(key.method) if key.method in ORDER else 9 for key in groups}


def plot_ablation(runs: Sequence[Run], out: Path, smooth: int = 10) -> list[Path]:
    """Fig. 7 and Fig. 8 for every scenario where at least two of a figure's methods have runs, one of them an
    ablation (AGRL beside KAN-IDRL alone is the main comparison, ``plot_learning_curves``), and the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agrl_ros.report.plots import learning_curves_figure

    groups = group(runs)
    written = []
    for scenario in dict.fromkeys(key.scenario for key in groups):
        mine = {key: rs for key, rs in groups.items() if key.scenario == scenario}
        palette = colours(list(mine))
        for name, (title, methods) in FIGURES.items():
            chosen = {key: rs for key, rs in mine.items() if key.method in methods}
            chosen = dict(sorted(chosen.items(), key=lambda kv: methods.index(kv[0].method)))
            present = {key.method for key in chosen}
            if len(present) < 2 or not present & ABLATIONS:
                continue
            missing = [label(m) for m in methods if m not in {key.method for key in chosen}]
            note = f"no finished runs yet: {', '.join(missing)}" if missing else ""
            fig = learning_curves_figure(
                scenario, chosen, smooth, spread="ci", heading=f"{title}, {scenario}", colours=palette, note=note
            )
            path = out / f"{name}_{scenario}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
        if {key.method for key in mine} & ABLATIONS:
            fig = summary_figure(scenario, mine, palette)
            path = out / f"ablation_summary_{scenario}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    return written


def summary_figure(scenario: str, methods: dict[GroupKey, list[Run]], palette: dict[GroupKey, int]):
    """Training collisions (Table 4) and held-out test return per method: a dot per seed, the mean and its 95 % CI."""
    import matplotlib.pyplot as plt

    keys = sorted(methods, key=lambda k: ORDER.index(k.method) if k.method in ORDER else 99)
    measures = (
        ("training collisions (Table 4)", lambda r: float(r.column("collision").sum())),
        ("held-out test return", lambda r: r.eval["metrics"]["return"]["mean"] if r.eval else float("nan")),
    )
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4), layout="constrained")
    rng = np.random.default_rng(0)  # horizontal jitter of the dots only
    for ax, (title, measure) in zip(axes, measures, strict=True):
        counts = []
        for i, key in enumerate(keys):
            values = np.array([measure(r) for r in methods[key]])
            values = values[~np.isnan(values)]
            counts.append(values.size)
            if not values.size:
                continue
            colour = f"C{palette.get(key, 9)}"
            ax.scatter(i + rng.uniform(-0.18, 0.18, values.size), values, s=9, color=colour, alpha=0.6, lw=0)
            lo, hi = mean_ci(values)
            ax.errorbar(
                i,
                values.mean(),
                yerr=[[values.mean() - lo[0]], [hi[0] - values.mean()]],
                fmt="o",
                color="black",
                ms=4,
                capsize=3,
                lw=1.2,
            )
        ax.set_xticks(
            range(len(keys)),
            [f"{k.title}\n({n})" for k, n in zip(keys, counts, strict=True)],
            rotation=35,
            ha="right",
            fontsize=8,
        )
        ax.set_title(title, fontsize=10)
        ax.tick_params(axis="y", labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(
        f"{scenario}: per seed (dots), mean and 95 % bootstrap CI (black); seeds with a value in brackets", fontsize=10
    )
    return fig
