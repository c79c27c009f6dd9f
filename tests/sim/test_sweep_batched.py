"""``agrl sweep`` with ``batch_seeds``: runs that share a method and settings train as one batched job, and each
run's directory holds exactly what its own job would have written."""

from __future__ import annotations

import csv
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
