"""The report's figures: a grid of every paper metric per scenario, bands within what a metric can be, and one
relevance colour scale shared with the viewers (agrl_ros.viewers)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib.image
import numpy as np
import torch

from agrl_ros.attribution import lrp
from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
from agrl_ros.report import find_runs, group
from agrl_ros.report.plots import band, heatmap_figure, learning_curves_figure, plot_learning_curves
from agrl_ros.training import CSV_COLUMNS
from agrl_ros.viewers import relevance_colour, scale


def make_run(folder: Path, method: str, seed: int, returns: list[float]) -> None:
    """A run directory in the training loop's layout: run.json and one episodes.csv row per return."""
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"scenario": "lane-change", "method": method, "seed": seed}))
    with (folder / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        for e, ret in enumerate(returns):
            writer.writerow({**dict.fromkeys(CSV_COLUMNS, 0), "episode": e, "return": ret, "total_steps": 10 * (e + 1)})


def test_every_metric_in_a_grid_that_fits_a_readme(tmp_path: Path) -> None:
    for seed, returns in enumerate(([0.0, 5.0, 1.0, 8.0, 2.0, 9.0], [4.0, 0.0, 6.0, 1.0, 7.0, 0.0])):
        make_run(tmp_path / "runs" / f"dueling-s{seed}", "dueling", seed, returns)
    runs = find_runs([tmp_path / "runs"])
    for run in runs:  # a cost whose mean ± std would reach below 0
        for e, row in enumerate(run.rows):
            row["safety_cost"] = float((e + run.seed) % 2)
    (path,) = plot_learning_curves(runs, tmp_path, smooth=2)
    height, width = matplotlib.image.imread(path).shape[:2]
    assert width <= 1000 and height <= 0.8 * width, (width, height)
    methods = {key: members for key, members in group(runs).items()}
    for scenario, merge in (("lane-change", False), ("yielding", True), ("merging", False)):
        fig = learning_curves_figure(scenario, methods, smooth=2)
        titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
        expected = ["cumulative reward", "success rate", "average speed [m/s]", "safety cost", "comfort cost"]
        assert titles == expected + (["merge-speed cost"] if merge else [])
        safety = fig.axes[3]
        lowest = min(c.get_paths()[0].vertices[:, 1].min() for c in safety.collections)
        assert lowest >= 0.0  # the band of a cost stops at 0
    low, high = band(np.array([0.9, 0.1]), np.array([0.3, 0.3]), "success")
    assert np.allclose(low, [0.6, 0.0]) and np.allclose(high, [1.0, 0.4])


def test_heatmap_uses_the_viewers_colour_scale() -> None:
    ckpt = load_checkpoint(shipped_policy_path("lane-change"))
    state = np.linspace(-0.5, 0.5, len(ckpt.feature_names), dtype=np.float32)
    relevance = lrp(ckpt.model, torch.as_tensor(state)[None])[0].numpy().reshape(len(ckpt.action_names), 6, 6)
    fig = heatmap_figure(ckpt, state)
    images = [ax.images[0].get_array() for ax in fig.axes if ax.images][: len(ckpt.action_names)]
    for action, image in enumerate(images):
        assert np.array_equal(np.asarray(image), relevance_colour(relevance[action]))
    bar = fig.axes[-1]
    ticks = {t.get_text(): x for t, x in zip(bar.get_xticklabels(), bar.get_xticks(), strict=True)}
    assert np.isclose(ticks["1"], scale(1.0)) and np.isclose(ticks["-0.1"], scale(-0.1))
