"""Every user mistake on the `agrl` command line is one line on stderr and exit code 2, never a traceback.

Real processes (``python -m agrl_ros.cli``), each case from the hardening issue; run two at a time.
"""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from agrl_ros.checkpoint import shipped_policy_path

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.processes  # real CLI / env-child processes: not in scripts/test --quick


def agrl(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=cwd
    )


def test_user_mistakes_are_one_line_and_exit_2(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"scenario": "lane-change", "method": "dueling", "seed": 0}))
    (run / "episodes.csv").write_text("episode,return\n")
    out = str(tmp_path / "new")
    cases = {
        "--prior /nonexistent: no such file": ["train", "--method", "agrl", "--prior", "/nonexistent", "--out", out],
        f"--prior {tmp_path}: no such file": ["train", "--method", "agrl", "--prior", str(tmp_path), "--out", out],
        "/nonexistent": ["prior", "--checkpoint", "/nonexistent", "--out", out],
        "--states: 0 is below the minimum 1": ["prior", "--checkpoint", "x", "--out", out, "--states", "0"],
        "--smooth: 0 is below the minimum 1": ["report", str(run), "--out", out, "--smooth", "0"],
        "--window: 0 is below the minimum 1": ["report", str(run), "--out", out, "--window", "0"],
        "missing.pt": ["report", str(run), "--out", out, "--heatmap", str(tmp_path / "missing.pt")],
        "no run with a finished episode": ["report", str(run), "--out", out],
        "--checkpoint-every: 0 is below": ["train", "--method", "dueling", "--out", out, "--checkpoint-every", "0"],
        "--episodes: 0 is below the minimum 1": ["train", "--method", "dueling", "--out", out, "--episodes", "0"],
        "--episodes: -1 is below the minimum 1": ["train", "--method", "dueling", "--out", out, "--episodes", "-1"],
        "eval: argument --episodes: 0 is below": ["eval", "--episodes", "0"],
        "--set lr='abc': expected a number": ["train", "--method", "dueling", "--out", out, "--set", "lr=abc"],
        "--set durationn: not a training setting": [
            "train",
            "--method",
            "dueling",
            "--out",
            out,
            "--set",
            "durationn=5",
        ],
        "--env foo: not lane-change config keys": ["train", "--method", "dueling", "--out", out, "--env", "foo=1"],
        "already holds a run": ["train", "--method", "dueling", "--out", str(run), "--episodes", "1"],
        "/nonexistent.pt": ["eval", "--checkpoint", "/nonexistent.pt"],
        "is a lane-change policy, not a merging one": [
            "eval",
            "--checkpoint",
            str(shipped_policy_path()),
            "--scenario",
            "merging",
        ],
        "--fps: 0 must be greater than 0": ["sim", "--fps", "0", "--video", str(tmp_path / "v.gif")],
        "cannot write /nonexistent/dir/v.gif": ["sim", "--video", "/nonexistent/dir/v.gif", "--max-steps", "2"],
        "expected KEY=VALUE": ["sim", "--env", "duration"],
        "/nonexistent: no metadata.yaml and no .mcap file": ["render", "/nonexistent", "--out", out + ".png"],
        "README.md: not a readable checkpoint": ["eval", "--checkpoint", str(ROOT / "README.md")],
        "argument --method: invalid choice: 'dqnn'": ["fleet", "--method", "dqnn", "--steps", "10"],
        "--env durationn: not lane-change config keys": ["fleet", "--env", "durationn=5"],
        "fleet: --prior /nonexistent.pt: no such file": ["fleet", "--prior", "/nonexistent.pt"],
        "demo: --env durationn: not lane-change config keys": ["demo", "--episodes", "1", "--env", "durationn=5"],
        "--workers: 0 is below the minimum 1": ["sweep", "grid.toml", "--workers", "0"],
        "headroom: argument --episodes: 0 is below": ["headroom", "--episodes", "0"],
        "'bad ns': namespace must not contain": ["record", str(tmp_path / "bag"), "--namespace", "bad ns"],
        "--actors: 0 is below the minimum 1": ["fleet", "--actors", "0"],
        "'a-b': namespace must not contain": ["fleet", "--namespace", "a-b"],
    }
    with ThreadPoolExecutor(2) as pool:
        results = dict(zip(cases, pool.map(lambda argv: agrl(*argv), cases.values()), strict=True))
    for expected, result in results.items():
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2, (expected, result.returncode, result.stderr)
        assert len(lines) == 1 and lines[0].startswith("agrl ") and expected in lines[0], (expected, result.stderr)
        assert "Traceback" not in result.stdout + result.stderr
        assert "weights_only" not in result.stderr  # torch's advice to unpickle anything is never passed on


def test_version_and_a_streamed_video(tmp_path: Path) -> None:
    version = agrl("--version")
    assert version.returncode == 0 and version.stdout.startswith("agrl ")
    gif = tmp_path / "ep.gif"
    sim = agrl("sim", "--scenario", "merging", "--policy", "expert", "--max-steps", "2", "--video", str(gif))
    assert sim.returncode == 0, sim.stderr
    assert gif.stat().st_size > 1000 and "wrote 10 frames" in sim.stderr  # 2 decisions x 5 sub-steps


@pytest.mark.parametrize("bad", ["train --force", "eval --json"])
def test_no_traceback_when_debug_is_off(bad: str, tmp_path: Path) -> None:
    """Options that are fine stay fine: --force replaces a run, and eval of the shipped policy still works."""
    if bad.startswith("train"):
        run = tmp_path / "r"
        first = agrl(
            "train",
            "--method",
            "dueling",
            "--episodes",
            "1",
            "--max-steps",
            "5",
            "--out",
            str(run),
            "--no-progress",
            "--env",
            "duration=5",
        )
        assert first.returncode == 0, first.stderr
        again = agrl(
            "train",
            "--method",
            "dueling",
            "--episodes",
            "1",
            "--max-steps",
            "5",
            "--out",
            str(run),
            "--no-progress",
            "--env",
            "duration=5",
            "--force",
        )
        assert again.returncode == 0, again.stderr
    else:
        result = agrl("eval", "--episodes", "1", "--env", "duration=5", "--json")
        assert result.returncode == 0 and json.loads(result.stdout.strip().splitlines()[-1])["episodes"] == 1


@pytest.mark.ros
def test_a_node_that_fails_is_named_with_its_reason_and_log(tmp_path: Path) -> None:
    """The fleet's trainer refuses a prior made for another scenario: one line with its reason and its log."""
    prior = ROOT / "agrl_ros" / "policies" / "lane_change_prior.pt"
    argv = ["--actors", "1", "--steps", "5", "--scenario", "yielding", "--prior", str(prior), "--out", str(tmp_path)]
    result = agrl("fleet", *argv, timeout=240)
    failed = [line for line in result.stderr.splitlines() if "trainer_node exited with status" in line]
    assert result.returncode == 1 and len(failed) == 1, result.stderr[-3000:]
    log = Path(failed[0].rsplit("(log: ", 1)[1].rstrip(")"))
    assert log.name.endswith("trainer_node.log") and log.is_file(), failed
    reason = failed[0].split("exited with status", 1)[1]
    assert "prior" in reason.lower() and reason.split(": ", 1)[1].split(" (log: ")[0].strip() in log.read_text()
