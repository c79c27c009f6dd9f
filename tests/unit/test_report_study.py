"""The study report: unfinished runs are never pooled, a grid's missing runs are named, §5.4's figures, and the
statistics beside them (the "stays above R_th" criterion, the minimum detectable effect, bootstrap bands).

Run directories are written by hand in the training loop's layout (run.json + episodes.csv); the command runs
through ``agrl_ros.cli.main`` in this process.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from agrl_ros import report
from agrl_ros.cli import main as agrl
from agrl_ros.report.ablation import plot_ablation
from agrl_ros.report.stats import mean_ci, minimum_detectable_effect, moving_average, stays_above_episode
from agrl_ros.training import CSV_COLUMNS


def make_run(folder: Path, method: str, seed: int, returns: list[float], episodes: int, done: bool = True) -> None:
    folder.mkdir(parents=True)
    meta = {"scenario": "lane-change", "method": method, "seed": seed, "episodes": episodes, "max_steps": None}
    (folder / "run.json").write_text(json.dumps(meta))
    with (folder / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        for e, ret in enumerate(returns):
            row = {**dict.fromkeys(CSV_COLUMNS, 0), "episode": e, "return": ret, "total_steps": 10 * (e + 1)}
            row.update(collision=int(ret < 1.0), safety_cost=float((e + seed) % 2))
            writer.writerow(row)
    if done:
        (folder / "done.json").write_text("{}")


def test_an_unfinished_run_is_left_out_and_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for seed in (0, 1):
        make_run(tmp_path / "g" / f"agrl-s{seed}", "agrl", seed, [1.0, 2.0, 3.0, 4.0], episodes=4)
    make_run(tmp_path / "g" / "agrl-s2", "agrl", 2, [50.0, 50.0], episodes=4)  # still training: 2 of 4 episodes
    out = tmp_path / "r"
    assert agrl(["report", str(tmp_path / "g"), "--out", str(out), "--window", "2", "--threshold", "100"]) == 0
    err = capsys.readouterr().err
    assert "left out" in err and "agrl-s2 is unfinished (2/4 episodes)" in err
    row = next(line for line in (out / "training.md").read_text().splitlines() if "| AGRL |" in line)
    assert row.split(" | ")[2] == "2"  # two seeds, not three: the unfinished run's returns are not in the mean
    assert "3.50 ± 0.00" in row  # final return (last W = 2) of the two finished runs only
    assert "| 2: 0-1 | 2 (2/4 ep) | — |" in (out / "coverage.md").read_text()
    capsys.readouterr()
    assert agrl(["report", str(tmp_path / "g"), "--out", str(out), "--unfinished", "--window", "2"]) == 0
    rows = [line for line in (out / "training.md").read_text().splitlines() if "| AGRL" in line]
    assert [r.split(" | ")[1:3] for r in rows] == [["AGRL", "2"], ["AGRL (unfinished)", "1"]]  # apart, not pooled


def test_a_grid_report_names_missing_and_unevaluated_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text(
        'out = "runs"\nscenarios = ["lane-change"]\nmethods = ["agrl", "agrl-cosdir", "agrl-topk", "agrl-fast"]\n'
        'seeds = [0, 1, 2]\n[budget.lane-change]\nepisodes = 4\n[report]\nout = "report"\n'
        '[variants.agrl-fast]\nmethod = "agrl"\ntrain = {lr = 0.001}\n'
    )
    for seed in (0, 1, 2):
        make_run(tmp_path / "runs" / "lane-change" / f"agrl-s{seed}", "agrl", seed, [1.0, 2, 3, 4], episodes=4)
    for seed in (0, 1):
        make_run(tmp_path / "runs" / "lane-change" / f"agrl-cosdir-s{seed}", "agrl-cosdir", seed, [0, 1, 2, 2], 4)
    # trained to its budget, but the sweep has not evaluated it yet (no done.json): not a result yet
    make_run(tmp_path / "runs" / "lane-change" / "agrl-cosdir-s2", "agrl-cosdir", 2, [0.0, 9, 9, 9], 4, done=False)
    assert agrl(["report", "--grid", str(grid)]) == 0
    coverage = (tmp_path / "report" / "coverage.md").read_text()
    assert "| AGRL | 3: 0-2 | — | — |" in coverage
    assert "| AGRL-CosDir | 2: 0-1 | 2 (trained, not evaluated yet) | — |" in coverage
    assert "| AGRL-TopK | 0 | — | 0-2 |" in coverage  # a method of the grid with no run at all is named
    assert "| agrl-fast | 0 | — | 0-2 |" in coverage  # a [variants] name, not AGRL's own runs
    assert "not evaluated yet" in capsys.readouterr().err
    figures = sorted(p.name for p in (tmp_path / "report").glob("fig*.png"))
    assert figures == ["fig8_signal_ablation_lane-change.png"]  # Fig. 7 needs two of its methods: only AGRL here
    assert agrl(["report", "--grid", str(grid), str(tmp_path / "runs")]) == 2  # a grid reports its own runs only


def test_ablation_figures_keep_cost_bands_above_zero_and_name_missing_methods(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for method in ("agrl", "agrl-wo-ase", "agrl-wo-pa"):
        for seed in range(4):
            make_run(tmp_path / f"{method}-s{seed}", method, seed, list(rng.normal(5, 3, 12)), episodes=12)
    make_run(tmp_path / "main" / "kan-idrl-s0", "kan-idrl", 0, list(rng.normal(5, 3, 12)), episodes=12)
    main_comparison = [r for r in report.find_runs([tmp_path]) if r.method in ("agrl", "kan-idrl")]
    assert plot_ablation(main_comparison, tmp_path / "main", smooth=3) == []  # AGRL vs KAN-IDRL is no ablation
    runs = [r for r in report.find_runs([tmp_path]) if r.method != "kan-idrl"]
    import matplotlib.image

    paths = plot_ablation(runs, tmp_path, smooth=3)
    assert [p.name for p in paths] == [
        "fig7_component_ablation_lane-change.png",
        "fig8_signal_ablation_lane-change.png",
        "ablation_summary_lane-change.png",
    ]
    for path in paths:
        height, width = matplotlib.image.imread(path).shape[:2]
        assert width <= 1000 and height <= 0.8 * width
    from agrl_ros.report.plots import learning_curves_figure

    fig = learning_curves_figure("lane-change", report.group(runs), smooth=3, spread="ci", heading="Fig. 7 (no KAN)")
    safety = fig.axes[3]
    assert min(c.get_paths()[0].vertices[:, 1].min() for c in safety.collections) >= 0.0
    assert "95 % bootstrap CI" in fig._suptitle.get_text() and "Fig. 7 (no KAN)" in fig._suptitle.get_text()


def _stays_above_slow(returns: list[float], window: int, threshold: float) -> int | None:
    avg = moving_average(np.array(returns), window)
    for e in range(len(returns)):
        if all(a >= threshold for a in avg[e:]):
            return e + 1
    return None


def test_stays_above_against_an_explicit_loop() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        returns = list(rng.normal(0, 1, 20).cumsum())
        threshold = float(rng.normal(0, 2))
        assert stays_above_episode(returns, 3, threshold) == _stays_above_slow(returns, 3, threshold)
    # reaching R_th once and falling back is eq. 34's convergence, but not "stays above"
    assert stays_above_episode([0, 10, 0, 0], 1, 5) is None and report.convergence_episode([0, 10, 0, 0], 1, 5) == 2
    assert stays_above_episode([0, 10, 0, 10, 10], 1, 5) == 4


def test_minimum_detectable_effect_has_the_power_it_claims() -> None:
    rng = np.random.default_rng(2)
    a, b = rng.normal(0, 10, 16), rng.normal(0, 10, 16)
    mde = minimum_detectable_effect(a, b)
    pooled = np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2)
    dof, nc = 30, mde / (pooled * np.sqrt(2 / 16))
    crit = scipy.stats.t.ppf(0.975, dof)
    power = scipy.stats.nct.sf(crit, dof, nc) + scipy.stats.nct.cdf(-crit, dof, nc)  # the t-test's exact power
    assert 0.78 < power < 0.82, power
    assert minimum_detectable_effect(a[:5], b[:5]) > mde  # fewer seeds: only larger effects are found


def test_bootstrap_band_against_an_explicit_loop() -> None:
    rng = np.random.default_rng(3)
    values = rng.normal(0, 1, (6, 4))
    values[0, 0] = np.nan  # a seed without a moving average yet at that episode
    lo, hi = mean_ci(values, draws=500, seed=7)
    idx = np.random.default_rng(7).integers(0, 6, (500, 6))
    for col in range(4):
        means = [np.nanmean(values[i, col]) for i in idx]
        assert np.isclose(lo[col], np.nanquantile(means, 0.025)) and np.isclose(hi[col], np.nanquantile(means, 0.975))
    assert np.all(lo <= np.nanmean(values, 0)) and np.all(np.nanmean(values, 0) <= hi)


def test_a_grid_reports_the_runs_of_the_grids_it_names_beside_its_own(tmp_path: Path) -> None:
    """[report] with: the baselines' grid sets AGRL's runs (another grid's) beside its own, in every table and in
    coverage.md; a name that is not a grid file is one clear error."""

    def common(method: str) -> str:
        head = f'out = "runs"\nscenarios = ["lane-change"]\nmethods = ["{method}"]\nseeds = [0, 1]\n'
        return head + "[budget.lane-change]\nepisodes = 4\n"

    (tmp_path / "main.toml").write_text(common("agrl"))
    grid = tmp_path / "baselines.toml"
    grid.write_text(common("dqn") + '[report]\nout = "report"\nwith = ["main.toml"]\n')
    for method in ("agrl", "dqn"):
        for seed in (0, 1):
            returns = [1.0, 2, 3, 4] if method == "agrl" else [0.0, 0, 1, 2]
            make_run(tmp_path / "runs" / "lane-change" / f"{method}-s{seed}", method, seed, returns, episodes=4)
    assert agrl(["report", "--grid", str(grid)]) == 0
    coverage = (tmp_path / "report" / "coverage.md").read_text()
    assert "| AGRL | 2: 0-1 | — | — |" in coverage and "| DQN | 2: 0-1 | — | — |" in coverage
    assert "| DQN |" in (tmp_path / "report" / "comparison.md").read_text()  # AGRL − DQN
    grid.write_text(common("dqn") + '[report]\nout = "report"\nwith = ["nothing.toml"]\n')
    assert agrl(["report", "--grid", str(grid)]) == 2
