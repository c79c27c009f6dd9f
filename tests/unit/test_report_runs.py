"""`agrl report` never pools unlike runs: duplicates and unequal budgets are refused, labels keep runs apart.

Run directories are written by hand (run.json + episodes.csv in the training loop's layout); the command runs
through ``agrl_ros.cli.main`` in this process (its refusals happen before any figure is drawn).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from agrl_ros import report
from agrl_ros.cli import main as agrl
from agrl_ros.training import CSV_COLUMNS


def make_run(
    folder: Path, method: str, seed: int, returns: list[float], episodes: int | None = None, max_steps=None
) -> Path:
    folder.mkdir(parents=True)
    meta = {"scenario": "lane-change", "method": method, "seed": seed, "episodes": episodes or len(returns)}
    (folder / "run.json").write_text(json.dumps({**meta, "max_steps": max_steps}))
    with (folder / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        for e, ret in enumerate(returns):
            row = dict.fromkeys(CSV_COLUMNS, 0)
            row.update(episode=e, steps=10, total_steps=10 * (e + 1), success=1)
            row["return"] = ret
            writer.writerow(row)
    return folder


def test_a_seed_twice_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_run(tmp_path / "mine", "dueling", 0, [1.0] * 4)
    make_run(tmp_path / "grid" / "dueling-s0", "dueling", 0, [2.0] * 4)
    make_run(tmp_path / "grid" / "dueling-s1", "dueling", 1, [3.0] * 4)
    out = tmp_path / "report"
    assert agrl(["report", str(tmp_path / "mine"), str(tmp_path / "grid"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "both dueling seed 0 on lane-change" in err[0] and "--label" in err[0], err
    assert not out.exists()  # refused before anything was written


def test_labels_keep_runs_apart(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_run(tmp_path / "mine", "dueling", 0, [1.0] * 4)
    make_run(tmp_path / "grid" / "dueling-s0", "dueling", 0, [2.0] * 4)
    make_run(tmp_path / "grid" / "dueling-s1", "dueling", 1, [4.0] * 4)
    runs = report.find_runs([tmp_path / "mine", tmp_path / "grid"], ["mine", "grid"])
    report.check_runs(runs)
    table = report.training_table(runs, window=2, threshold=100.0)
    rows = [line for line in table.splitlines() if line.startswith("| lane-change")]
    assert [row.split(" | ")[1:3] for row in rows] == [["Dueling DQN (mine)", "1"], ["Dueling DQN (grid)", "2"]]
    assert "3.00 ± 1.41" in rows[1] and "1.00 ± 0.00" in rows[0]  # the final returns of each group alone
    out = tmp_path / "report"
    assert agrl(["report", str(tmp_path / "mine"), str(tmp_path / "grid"), "--apart", "--out", str(out)]) == 0
    assert f"Dueling DQN ({tmp_path / 'grid'})" in (out / "training.md").read_text()
    capsys.readouterr()
    assert agrl(["report", str(tmp_path / "mine"), "--label", "a", "b", "--out", str(out)]) == 2
    assert "2 labels for 1 directories" in capsys.readouterr().err


def test_unequal_budgets_in_a_scenario_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_run(tmp_path / "a" / "dueling-s0", "dueling", 0, [1.0] * 4, episodes=4)
    make_run(tmp_path / "a" / "kan-idrl-s0", "kan-idrl", 0, [1.0] * 4, episodes=4, max_steps=30)
    assert agrl(["report", str(tmp_path / "a"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ran 4 episodes" in err[0] and "4 episodes / 30 decisions" in err[0], err


def test_docs_is_written_only_when_asked(tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    make_run(tmp_path / "runs" / "dueling-s0", "dueling", 0, [1.0] * 4)
    monkeypatch.chdir(tmp_path)
    assert agrl(["report", "runs", "--out", "docs/results"]) == 2
    assert "--update-docs" in capsys.readouterr().err and not (tmp_path / "docs").exists()
    assert agrl(["report", "runs", "--out", "docs/results", "--update-docs"]) == 0
    assert (tmp_path / "docs" / "results" / "training.md").exists()
    assert agrl(["report", "runs"]) == 0  # the default folder is under runs/
    assert (tmp_path / "runs" / "report" / "training.md").exists()
