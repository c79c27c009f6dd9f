"""``agrl sweep``: a tiny grid through the real CLI, local processes and a local Ray instance.

Two stages (the KAN-IDRL run → its prior → the AGRL run that uses it), held-out evaluation, the report, a
re-run that does nothing, and a failing run that is reported without stopping the others.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agrl_ros.report import bootstrap_ci, permutation_p
from agrl_ros.sweep import GridError, load_grid

pytestmark = pytest.mark.processes  # real CLI / env-child processes: not in scripts/test --quick

TINY = """
out = "grid"
scenarios = ["lane-change"]
methods = ["kan-idrl", "agrl"]
seeds = [0]
eval_episodes = 1
checkpoint_every = 1

[budget.lane-change]
episodes = 2
max_steps = 30

[prior]
method = "kan-idrl"
seed = 0
states = 10

[env]
duration = 12

[train]
buffer_size = 500
batch_size = 8
learning_starts = 8

[report]
out = "report"
"""


def _sweep(grid: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "sweep", str(grid), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=grid.parent,
    )


def test_local_grid_runs_both_stages_then_does_nothing(tmp_path: Path) -> None:
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY)
    first = _sweep(grid, "--workers", "2")
    assert first.returncode == 0, first.stdout + first.stderr
    runs = tmp_path / "grid" / "lane-change"
    for name in ("kan-idrl-s0", "agrl-s0"):
        done = json.loads((runs / name / "done.json").read_text())
        assert (done["episodes"] == 2 or done["steps"] >= 30) and (runs / name / "eval.json").exists()
    prior = (runs / "prior.pt").stat().st_mtime
    assert (runs / "prior.pt").stat().st_mtime_ns < (runs / "agrl-s0" / "run.json").stat().st_mtime_ns
    assert json.loads((runs / "agrl-s0" / "run.json").read_text())["prior"] == str(runs / "prior.pt")
    assert (tmp_path / "report" / "training.md").exists() and (tmp_path / "report" / "test.md").exists()
    assert "2/2 runs finished, 0 failed" in first.stdout

    again = _sweep(grid, "--workers", "2", "--no-report")
    assert again.returncode == 0 and "start" not in again.stdout + again.stderr
    assert (runs / "prior.pt").stat().st_mtime == prior


def test_a_failing_run_is_reported_and_the_others_finish(tmp_path: Path) -> None:
    grid = tmp_path / "bad.toml"
    text = TINY.replace('methods = ["kan-idrl", "agrl"]', 'methods = ["dueling"]')
    text = text.replace("seeds = [0]", "seeds = [0, 1]")
    # a scenario config that the env refuses at its first reset (3 lanes, 4 speed bands): both runs fail
    grid.write_text(text.replace("[env]\nduration = 12", "[env]\nduration = 12\n[env.lane-change]\nlanes_count = 3"))
    broken = _sweep(grid, "--workers", "2", "--no-report")
    assert broken.returncode == 1
    assert "FAILED  lane-change/dueling-s0: ValueError: lane_speeds has 4 bands for 3 lanes" in broken.stdout
    assert "train.log" in broken.stdout and "Traceback" not in broken.stdout + broken.stderr

    grid.write_text(text)
    fixed = _sweep(grid, "--workers", "2", "--no-report")
    assert fixed.returncode == 0 and "2/2 runs finished" in fixed.stdout


def test_grid_files_are_checked_against_the_real_names(tmp_path: Path) -> None:
    grid = tmp_path / "g.toml"
    cases = {
        "methods": TINY.replace('"kan-idrl", "agrl"', '"agrl", "ppo"'),
        "unknown keys": "seedz = [0]\n" + TINY,
        "lrr": TINY.replace("buffer_size = 500", "lrr = 1e-3"),
        "durationn": TINY.replace("duration = 12", "durationn = 12"),
        "heatmapp": TINY.replace('out = "report"', 'out = "report"\nheatmapp = "x.pt"'),
        "eval_split": 'eval_split = "tset"\n' + TINY,
    }
    for message, text in cases.items():
        grid.write_text(text)
        with pytest.raises(GridError, match=message):
            load_grid(grid)
    bad_cli = _sweep(grid)
    assert bad_cli.returncode == 2 and bad_cli.stderr.startswith("agrl sweep: ") and "Traceback" not in bad_cli.stderr


def test_a_validation_grid_evaluates_on_the_validation_episodes(tmp_path: Path) -> None:
    """``eval_split = "validation"`` (a grid that chooses a setting) scores each run on the validation episodes,
    never the test episodes a test grid reports, and eval.json says which."""
    import time

    from agrl_ros.agents import build_agent
    from agrl_ros.evaluation import run_episodes
    from agrl_ros.sweep import _finish
    from agrl_ros.training import env_names, make_env

    grid = tmp_path / "g.toml"
    grid.write_text('eval_split = "validation"\n' + TINY.replace('"kan-idrl", "agrl"', '"dueling"'))
    (run,) = load_grid(grid).runs
    assert run.eval_split == "validation"
    env = make_env("lane-change", run.env)
    agent = build_agent("dueling", *env_names(env), "lane-change", 0)
    env.close()
    run.out.mkdir(parents=True)
    agent.save(run.out / "last.pt", replay=False)
    (run.out / "episodes.csv").write_text("wall_s\n1.0\n")
    _finish(run, {"steps": 1}, False, time.perf_counter())
    result = json.loads((run.out / "eval.json").read_text())
    assert result["split"] == "validation"
    splits = {
        split: run_episodes(agent.model, "lane-change", 1, 0, run.env, split=split) for split in ("validation", "test")
    }
    assert result["per_episode"] == splits["validation"] != splits["test"]


def test_ray_backend_lands_in_the_same_layout(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="ray is installed by scripts/setup from requirements-ray.txt")
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY)
    result = _sweep(grid, "--backend", "ray", "--workers", "2", "--no-report", timeout=400)
    assert result.returncode == 0, result.stdout + result.stderr
    for name in ("kan-idrl-s0", "agrl-s0"):
        assert (tmp_path / "grid" / "lane-change" / name / "done.json").exists()


def test_statistics_of_the_comparison() -> None:
    a, b = [1.0, 2.0, 3.0, 4.0, 5.0], [6.0, 7.0, 8.0, 9.0, 10.0]
    assert permutation_p(a, b) == pytest.approx(2 / 252)  # only the two extreme splits are as far apart
    assert permutation_p(a, a) == 1.0
    lo, hi = bootstrap_ci(a, b)
    assert lo < -5.0 < hi < 0.0


def test_env_and_set_apply_to_every_run_but_never_change_a_started_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agrl_ros.cli import main as agrl
    from agrl_ros.commands.sweep import with_overrides

    grid_file = tmp_path / "tiny.toml"
    grid_file.write_text(TINY)
    grid = with_overrides(load_grid(grid_file), ["duration=9"], ["lr=0.001"])
    assert all(r.env["duration"] == 9 and r.train["lr"] == 0.001 and r.train["batch_size"] == 8 for r in grid.runs)
    assert all(p[3]["duration"] == 9 for p in grid.priors.values())  # the prior's rollouts too
    assert agrl(["sweep", str(grid_file), "--dry-run", "--env", "durationn=9"]) == 2
    assert "--env durationn: not lane-change config keys" in capsys.readouterr().err
    started = load_grid(grid_file).runs[0]
    started.out.mkdir(parents=True)
    (started.out / "run.json").write_text(json.dumps({"env_config": started.env, "overrides": started.train}))
    assert agrl(["sweep", str(grid_file), "--dry-run"]) == 0
    assert agrl(["sweep", str(grid_file), "--dry-run", "--set", "lr=0.001"]) == 2
    assert f"{started.name} was started with" in capsys.readouterr().err


def test_only_and_batch_seeds_select_and_pack_part_of_a_grid(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agrl_ros.cli import main as agrl

    grid_file = tmp_path / "tiny.toml"
    grid_file.write_text(TINY.replace("seeds = [0]\n", "seeds = [0, 1, 2]\nbatch_seeds = 2\n"))

    def dry_run(*args: str) -> tuple[list[str], list[list[str]]]:
        assert agrl(["sweep", str(grid_file), "--dry-run", *args]) == 0
        lines = [line.split() for line in capsys.readouterr().out.splitlines()]
        return [words[1] for words in lines if words[0] != "batch"], [
            words[1:] for words in lines if words[0] == "batch"
        ]

    agrl_runs = ["lane-change/agrl-s0", "lane-change/agrl-s1", "lane-change/agrl-s2"]
    # AGRL waits for the prior made from KAN-IDRL seed 0, so that run comes too, but not KAN-IDRL's other seeds
    runs, batches = dry_run("--only", "lane-change/agrl")
    assert runs == ["lane-change/kan-idrl-s0", *agrl_runs]
    assert batches == [["lane-change/kan-idrl-s0"], agrl_runs[:2], agrl_runs[2:]]
    assert dry_run("--only", "lane-change/agrl", "--batch-seeds", "3")[1] == [["lane-change/kan-idrl-s0"], agrl_runs]
    prior = load_grid(grid_file).priors["lane-change"][1]
    prior.parent.mkdir(parents=True)
    prior.write_bytes(b"")  # once the prior is made, its source run is no longer needed
    assert dry_run("--only", "lane-change/agrl")[0] == agrl_runs
    left_out = load_grid(grid_file).runs[1]  # kan-idrl-s1, started with the grid's own settings
    left_out.out.mkdir(parents=True)
    (left_out.out / "run.json").write_text(json.dumps({"env_config": left_out.env, "overrides": left_out.train}))
    assert dry_run("--only", "lane-change/agrl", "--set", "lr=0.001")[0] == agrl_runs  # only chosen runs are checked
    runs, batches = dry_run("--only", "lane-change/kan-idrl-s[12]", "--batch-seeds", "1")
    assert runs == ["lane-change/kan-idrl-s1", "lane-change/kan-idrl-s2"] and batches == []
    assert agrl(["sweep", str(grid_file), "--dry-run", "--only", "merging/*"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--only merging/*: no run of" in err and "lane-change/kan-idrl-s0" in err
