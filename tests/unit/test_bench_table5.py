"""Table 5's training-time rows: runs of different engines or learners are never pooled, resumed runs are left out,
and a seed batch's rate is its seeds' decisions over the batch's one wall time."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from agrl_ros.benchmarks.table5 import training_times


def make_run(folder: Path, method: str, engine: str, wall: float, steps: int, batch=None, resumed=False) -> None:
    folder.mkdir(parents=True)
    meta = {"scenario": "lane-change", "method": method, "seed": 0, "env_config": {"road_engine": engine}}
    if batch:
        meta["batched_seeds"] = list(range(batch))
    (folder / "run.json").write_text(json.dumps(meta))
    (folder / "done.json").write_text(json.dumps({"steps": steps, "resumed": resumed}))
    with (folder / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, ["episode", "wall_s"])
        writer.writeheader()
        writer.writerows([{"episode": 0, "wall_s": wall / 2}, {"episode": 1, "wall_s": wall}])


def test_engines_and_learners_stay_apart(tmp_path: Path) -> None:
    make_run(tmp_path / "a" / "agrl-s0", "agrl", "fast", 100.0, 1000)
    make_run(tmp_path / "a" / "agrl-s1", "agrl", "fast", 300.0, 1500)
    make_run(tmp_path / "a" / "agrl-s2", "agrl", "fast", 1.0, 1000, resumed=True)  # its clock missed a segment
    make_run(tmp_path / "b" / "agrl-s0", "agrl", "jit", 50.0, 1000, batch=2)
    make_run(tmp_path / "b" / "agrl-s1", "agrl", "jit", 40.0, 1200, batch=2)
    make_run(tmp_path / "c" / "dueling-s0", "dueling", "jit", 40.0, 1200, batch=3)  # 1 of its batch's 3 seeds done
    rows = {(r["engine"], r["learner"]): r for r in training_times([str(tmp_path)]) if r["method"] == "agrl"}
    assert sorted(rows) == [("fast", "one-seed loop"), ("jit", "seed-batched (2 seeds)")]
    (partial,) = [r for r in training_times([str(tmp_path)]) if r["method"] == "dueling"]
    assert partial["decisions_per_s"] is None  # a batch's rate needs all of its seeds
    one = rows["fast", "one-seed loop"]
    assert one["runs"] == 2 and one["wall_s_mean"] == 200.0
    assert one["decisions_per_s"] == pytest.approx((1000 / 100 + 1500 / 300) / 2)
    assert rows["jit", "seed-batched (2 seeds)"]["decisions_per_s"] == pytest.approx(2200 / 50)
