"""The training loop on the real lane-change env: CSV, TensorBoard, checkpoints, resume; eval and report."""

import csv
import json

import numpy as np
import pytest
import torch

from agrl_ros import report
from agrl_ros.checkpoint import load_checkpoint, save_prior
from agrl_ros.evaluation import run_episodes, summarise
from agrl_ros.training import CSV_COLUMNS, code_version, train

FAST = {"buffer_size": 2_000, "batch_size": 16, "learning_starts": 16}
ENV = {"road_engine": "fast"}


def _rows(path):
    with open(path / "episodes.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    summary = train(
        "lane-change", "kan-idrl", 0, out, episodes=4, env_config=ENV, checkpoint_every=2, progress=False, **FAST
    )
    return out, summary


def test_smoke_run_writes_csv_tensorboard_and_checkpoint(smoke):
    out, summary = smoke
    rows = _rows(out)
    assert len(rows) == 4 and [int(r["episode"]) for r in rows] == [0, 1, 2, 3]
    required = {
        "episode",
        "return",
        "success",
        "collision",
        "avg_speed",
        "safety_cost",
        "comfort_cost",
        "merge_cost",
        "steps",
        "epsilon",
        "wall_s",
    }
    assert required <= set(rows[0]) and tuple(rows[0]) == CSV_COLUMNS
    assert sum(int(r["steps"]) for r in rows) == summary["steps"] == int(rows[-1]["total_steps"])
    assert all(float(r["epsilon"]) <= 1.0 for r in rows) and float(rows[-1]["wall_s"]) > 0
    assert list((out / "tb").glob("events.out.tfevents.*"))
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt.method == "kan-idrl" and ckpt.extra["episodes_done"] == 4
    assert (out / "last.replay.npz").exists() and (out / "last.state.pt").exists()
    assert json.loads((out / "run.json").read_text())["method"] == "kan-idrl"


def test_resume_reproduces_an_uninterrupted_run(tmp_path, smoke):
    full, _ = smoke
    part = tmp_path / "part"
    train(
        "lane-change",
        "kan-idrl",
        0,
        part,
        episodes=2,
        env_config=ENV,
        checkpoint_every=2,
        progress=False,
        tensorboard=False,
        **FAST,
    )
    with open(part / "episodes.csv", "a") as f:  # an episode written after the checkpoint, then a crash
        f.write("2,999,0,0,0,0,0,0,1,1,0,0,0,0,,0\n")
    meta = json.loads((part / "run.json").read_text())
    assert meta["code"] == [code_version()]
    (part / "run.json").write_text(json.dumps({**meta, "code": ["older-commit"]}))  # as if started by older code
    train(
        "lane-change",
        "kan-idrl",
        0,
        part,
        episodes=4,
        env_config=ENV,
        resume=True,
        checkpoint_every=2,
        progress=False,
        tensorboard=False,
        **FAST,
    )
    a, b = _rows(full), _rows(part)
    assert [r["episode"] for r in b] == ["0", "1", "2", "3"]
    for key in ("return", "steps", "total_steps", "updates", "explored"):
        assert [r[key] for r in a] == [r[key] for r in b], key
    assert json.loads((part / "run.json").read_text())["code"] == ["older-commit", code_version()]


def test_agrl_uses_the_prior_and_max_steps_budget(tmp_path, smoke):
    out, _ = smoke
    ckpt = load_checkpoint(out / "last.pt")
    prior = save_prior(
        tmp_path / "prior.pt", torch.linspace(0.0, 1.0, 36), feature_names=ckpt.feature_names, scenario="lane-change"
    )
    summary = train(
        "lane-change",
        "agrl",
        1,
        tmp_path / "agrl",
        episodes=50,
        prior=prior,
        env_config=ENV,
        max_steps=20,
        progress=False,
        tensorboard=False,
        **FAST,
    )
    assert summary["steps"] >= 20 and summary["episodes"] < 50
    model = load_checkpoint(tmp_path / "agrl" / "last.pt").model
    assert model.gate.gate()[-1] > model.gate.gate()[0]  # the most important feature got the widest gate


def test_eval_and_report(tmp_path, smoke):
    out, _ = smoke
    ckpt = load_checkpoint(out / "last.pt")
    rows = run_episodes(ckpt.model, "lane-change", 2, env_config=ENV)
    m = summarise(rows)
    assert m["episodes"]["mean"] == 2 and 0.0 <= m["success"]["mean"] <= 1.0
    (out / "eval.json").write_text(json.dumps({"episodes": 2, "metrics": m}))
    runs = report.find_runs([out])
    assert [(r.method, r.seed, len(r.rows)) for r in runs] == [("kan-idrl", 0, 4)]
    table = report.training_table(runs, window=2, threshold=-1e9)
    # reached at the first full window: episode 2, and the decisions made by its end
    steps_at_2 = int(runs[0].column("total_steps")[1])
    assert "KAN-IDRL" in table and f"| 2.0 ± 0.0 | {steps_at_2} ± 0 | 1/1 |" in table
    collisions = runs[0].column("collision").sum()
    assert f"| {1000 * collisions / runs[0].column('total_steps')[-1]:.1f} ± 0.0 |" in table  # per 1,000 decisions
    assert f"| lane-change | KAN-IDRL | 1 × 2 ep | {m['return']['mean']:.3f} ± 0.000 |" in report.test_table(runs)
    (out / "eval.json").write_text(json.dumps({"episodes": 2, "split": "validation", "metrics": m}))
    assert "| 1 × 2 validation ep |" in report.test_table(report.find_runs([out]))  # a choosing grid's, not test
    (out / "eval.json").write_text(json.dumps({"episodes": 2, "metrics": m}))
    reference = {"policy": "expert", "scenario": "lane-change", "episodes": 2, "metrics": m}
    (tmp_path / "expert-lane-change.json").write_text(json.dumps(reference))
    references = report.load_references([tmp_path])
    assert "| lane-change | reference: expert | 2 ep |" in report.test_table(runs, references)
    paths = report.plot_learning_curves(runs, tmp_path, smooth=2)
    paths += report.plot_learning_curves(runs, tmp_path, smooth=2, by="decisions")
    paths.append(report.plot_attribution_heatmap(ckpt, np.zeros(36, np.float32), tmp_path / "h.png"))
    assert all(p.stat().st_size > 1000 for p in paths)


def test_convergence_episode_eq_33_34():
    r = [0, 0, 10, 20, 30, 30, 0]
    assert report.convergence_episode(r, 3, 20.0) == 5  # (10 + 20 + 30)/3 = 20 at episode 5 (1-based)
    assert report.convergence_episode(r, 3, 26.0) == 6  # (20 + 30 + 30)/3 at episode 6
    assert report.convergence_episode(r, 3, 31.0) is None
    assert report.convergence_episode([50, 50], 3, 0.0) is None  # fewer episodes than W
    assert np.allclose(report.moving_average(np.arange(5.0), 2)[1:], [0.5, 1.5, 2.5, 3.5])
