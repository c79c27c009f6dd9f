"""Choosing the shipped policy: on validation episodes only, reported on test episodes that took no part.

Real checkpoints (the shipped merging policy, copied into two run directories) on the real merging scenario;
one episode per phase keeps it to a few seconds.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from agrl_ros.checkpoint import load_checkpoint, shipped_policy_path
from agrl_ros.cli import main as agrl
from agrl_ros.evaluation import run_episodes, summarise
from agrl_ros.report.selection import choose, find_candidates, select
from agrl_ros.seeds import TEST_SEED_BASE, VALIDATION_SEED_BASE, held_out_seed


def make_candidates(folder: Path, seeds: tuple[int, ...]) -> None:
    for seed in seeds:
        run = folder / f"agrl-s{seed}"
        run.mkdir(parents=True)
        shutil.copy(shipped_policy_path("merging"), run / "last.pt")
        (run / "run.json").write_text(json.dumps({"scenario": "merging", "method": "agrl", "seed": seed}))


def test_the_choice_sees_validation_episodes_only(tmp_path: Path) -> None:
    make_candidates(tmp_path, (0, 1))
    result = select(find_candidates([tmp_path]), validation=2, test=1)
    validation, test = set(result["validation"]["reset_seeds"]), set(result["test"]["reset_seeds"])
    assert not validation & test
    assert all(VALIDATION_SEED_BASE <= s < TEST_SEED_BASE for s in validation)  # never a test (or training) seed
    assert result["test"]["reset_seeds"] == [held_out_seed(0, 0)]  # the test episodes of agrl eval / eval.json
    # the same checkpoint twice: equal validation figures, so the tie goes to the lower training seed
    returns = [c["validation"]["return"]["mean"] for c in result["candidates"]]
    assert returns[0] == returns[1] and result["picked"]["seed"] == 0
    assert result["expert_test"]["episodes"]["mean"] == 1.0


def test_validation_figures_are_the_validation_split_and_not_the_test_one(tmp_path: Path) -> None:
    make_candidates(tmp_path, (0,))
    result = select(find_candidates([tmp_path]), validation=1, test=1)
    model = load_checkpoint(shipped_policy_path("merging")).model
    validation = summarise(run_episodes(model, "merging", 1, 0, {}, split="validation"))
    test = summarise(run_episodes(model, "merging", 1, 0, {}, split="test"))
    assert result["candidates"][0]["validation"] == validation
    assert result["picked_test"] == test and validation != test  # different episodes, different figures


def test_choose_prefers_return_then_fewer_collisions_then_lower_seed() -> None:
    rows = [
        {"return": 10.0, "collisions": 2, "seed": 0},
        {"return": 10.0, "collisions": 1, "seed": 5},
        {"return": 9.0, "collisions": 0, "seed": 1},
        {"return": 10.0, "collisions": 1, "seed": 3},
    ]
    assert choose(rows) == 3
    assert choose(rows[:3]) == 1


def test_select_refuses_what_it_cannot_compare(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert agrl(["select", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no run directory with run.json and last.pt" in capsys.readouterr().err
    make_candidates(tmp_path / "a", (0,))
    make_candidates(tmp_path / "b", (1,))
    (tmp_path / "b" / "agrl-s1" / "run.json").write_text(
        json.dumps({"scenario": "merging", "method": "agrl", "seed": 1, "env_config": {"road_engine": "jit"}})
    )
    assert agrl(["select", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "different scenario configs" in capsys.readouterr().err
