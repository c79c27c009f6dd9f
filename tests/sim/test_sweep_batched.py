"""``agrl sweep`` with ``batch_seeds``: runs that share a method and settings train as one batched job, and each
run's directory holds exactly what its own job would have written."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from agrl_ros.sweep import load_grid, pack

pytestmark = pytest.mark.processes

GRID = """
out = "grid"
scenarios = ["lane-change"]
methods = ["dueling", "kan-idrl"]
seeds = [0, 1, 2]
eval_episodes = 1
checkpoint_every = 1
{extra}

[budget.lane-change]
episodes = 2
max_steps = 40

[env]
duration = 12

[train]
buffer_size = 500
batch_size = 8
learning_starts = 8
"""


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


def test_pack_groups_by_method_and_settings(tmp_path):
    grid_file = tmp_path / "g.toml"
    grid_file.write_text(GRID.format(extra="batch_seeds = 2"))
    grid = load_grid(grid_file)
    jobs = pack(grid.runs, grid.batch_seeds)
    assert [[r.name for r in job] for job in jobs] == [
        ["lane-change/dueling-s0", "lane-change/dueling-s1"],
        ["lane-change/dueling-s2"],
        ["lane-change/kan-idrl-s0", "lane-change/kan-idrl-s1"],
        ["lane-change/kan-idrl-s2"],
    ]


def test_batched_grid_equals_one_job_per_run(tmp_path):
    """batch_seeds = 3 on the torch path against batch_seeds = 1: the same episodes in every run directory."""
    results = {}
    for name, extra in (("apart", ""), ("batched", 'batch_seeds = 3\nupdate = "torch"')):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "g.toml").write_text(GRID.format(extra=extra))
        done = subprocess.run(
            [sys.executable, "-m", "agrl_ros.cli", "sweep", "g.toml", "--workers", "2", "--no-report"],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=folder,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        runs = sorted((folder / "grid" / "lane-change").glob("*-s*"))
        assert len(runs) == 6 and all((r / "done.json").exists() and (r / "eval.json").exists() for r in runs)
        results[name] = {r.name: _rows(r / "episodes.csv") for r in runs}
    assert results["batched"] == results["apart"]


def test_a_trained_run_without_its_replay_buffer_is_only_evaluated(tmp_path):
    """A fresh clone of a run whose training finished but whose evaluation did not (done.json, eval.json and the
    uncommitted learner state are gone) is evaluated, not trained again; a checkpoint older than the CSV's last
    episode is not final, so that run starts again."""

    def sweep(*args: str) -> subprocess.CompletedProcess:
        done = subprocess.run(
            [sys.executable, "-m", "agrl_ros.cli", "sweep", "g.toml", "--workers", "1", "--no-report", *args],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=tmp_path,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        return done

    (tmp_path / "g.toml").write_text(GRID.format(extra="batch_seeds = 3"))
    sweep()
    runs = tmp_path / "grid" / "lane-change"
    trained, stale = runs / "dueling-s0", runs / "dueling-s1"
    before = {name: (trained / name).read_bytes() for name in ("episodes.csv", "eval.json", "last.pt")}
    summary, stale_rows = json.loads((trained / "done.json").read_text()), _rows(stale / "episodes.csv")
    for run in (trained, stale):
        for name in ("done.json", "eval.json", "last.state.pt", "last.replay.npz"):
            (run / name).unlink()
    rows = (stale / "episodes.csv").read_text().splitlines(keepends=True)
    (stale / "episodes.csv").write_text("".join([*rows, rows[-1]]))  # one episode more than the checkpoint holds

    lines = [line.split() for line in sweep("--dry-run").stdout.splitlines()]
    states = {words[1]: words[0] for words in lines if words[0] != "batch"}
    assert states["lane-change/dueling-s0"] == "eval" and states["lane-change/dueling-s1"] == "new"
    assert states["lane-change/dueling-s2"] == "done"
    assert [words[1:] for words in lines if words[0] == "batch"] == [
        ["lane-change/dueling-s0", "lane-change/dueling-s1"]
    ]

    sweep()
    assert {name: (trained / name).read_bytes() for name in before} == before
    again = json.loads((trained / "done.json").read_text())
    assert {k: again[k] for k in ("episodes", "collisions", "steps", "updates")} == {
        k: summary[k] for k in ("episodes", "collisions", "steps", "updates")
    }
    assert (stale / "done.json").exists() and _rows(stale / "episodes.csv") == stale_rows  # trained again
