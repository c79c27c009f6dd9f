"""The seed-batched learner: S seeds in one process are the S runs ``train`` makes one seed at a time."""

import csv

import pytest
import torch

from agrl_ros.batched import train_seeds
from agrl_ros.checkpoint import load_checkpoint
from agrl_ros.training import train

pytestmark = pytest.mark.processes  # the batch steps half its envs in a child process

SMALL = {"buffer_size": 2_000, "batch_size": 16, "learning_starts": 16}
ENV = {"road_engine": "fast"}
SEEDS = [0, 1, 2]


def _result(out):
    with open(out / "episodes.csv", newline="") as f:
        rows = [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]
    return rows, load_checkpoint(out / "last.pt").model.state_dict()


def _same(a, b):
    (rows_a, weights_a), (rows_b, weights_b) = a, b
    assert rows_a == rows_b
    assert weights_a.keys() == weights_b.keys()
    assert all(torch.equal(weights_a[k], weights_b[k]) for k in weights_a)


def _batched(tmp_path, method, update, seeds=SEEDS, tag="batch", **kwargs):
    outs = [tmp_path / tag / f"{method}-s{s}" for s in seeds]
    summaries = train_seeds(
        "lane-change",
        method,
        seeds,
        outs,
        episodes=4,
        env_config=ENV,
        max_steps=90,
        progress=False,
        tensorboard=False,
        update=update,
        **SMALL,
        **kwargs,
    )
    assert [s["out"] for s in summaries] == [str(o) for o in outs]
    return [_result(o) for o in outs]


@pytest.mark.parametrize("method", ["agrl-uniform-pa", "dueling", "icm"])
def test_batched_seeds_equal_single_runs_on_the_torch_path(tmp_path, method):
    """Same engine, same update path (torch): each seed's episodes and weights equal its own run, bit for bit."""
    batched = _batched(tmp_path, method, "torch")
    for seed, result in zip(SEEDS, batched, strict=True):
        out = tmp_path / "single" / f"{method}-s{seed}"
        train(
            "lane-change",
            method,
            seed,
            out,
            episodes=4,
            env_config=ENV,
            max_steps=90,
            progress=False,
            tensorboard=False,
            **SMALL,
        )
        single = _result(out)
        assert int(single[0][-1]["updates"]) > 20
        _same(result, single)
    assert batched[0][0] != batched[1][0]  # the seeds are different runs


@pytest.mark.parametrize(("method", "update"), [("dueling", "torch"), ("agrl-uniform-pa", "fused")])
def test_a_resumed_batch_continues_each_seed(tmp_path, method, update):
    """Stopped after 2 episodes and resumed to 4: every seed's rows and weights are the uninterrupted batch's."""
    whole = _batched(tmp_path, method, update, tag="whole")
    outs = [tmp_path / "parts" / f"{method}-s{s}" for s in SEEDS]
    common = dict(env_config=ENV, max_steps=90, progress=False, tensorboard=False, update=update, **SMALL)
    train_seeds("lane-change", method, SEEDS, outs, episodes=2, checkpoint_every=1, **common)
    train_seeds("lane-change", method, SEEDS, outs, episodes=4, resume=True, **common)
    for out, result in zip(outs, whole, strict=True):
        _same(_result(out), result)


def test_batched_seeds_on_the_jit_engine_equal_single_runs(tmp_path):
    """The batch's one compiled call for all envs gives each seed its single run (an engine of its own)."""
    jit = {"road_engine": "jit"}
    outs = [tmp_path / "batch" / f"s{s}" for s in SEEDS[:2]]
    common = dict(episodes=3, env_config=jit, max_steps=90, progress=False, tensorboard=False, **SMALL)
    train_seeds("lane-change", "dueling", SEEDS[:2], outs, update="torch", **common)
    for seed, out in zip(SEEDS[:2], outs, strict=True):
        train("lane-change", "dueling", seed, tmp_path / f"single{seed}", **common)
        _same(_result(out), _result(tmp_path / f"single{seed}"))


@pytest.mark.parametrize("method", ["agrl-uniform-pa", "kan-idrl"])
def test_the_fused_update_gives_each_seed_the_run_it_makes_alone(tmp_path, method):
    """The fused step's arithmetic per seed does not depend on the other seeds in the call: S = 3 equals three
    batches of one, bit for bit; and it learns (its weights leave the torch path's by rounding only)."""
    batched = _batched(tmp_path, method, "fused")
    for seed, result in zip(SEEDS, batched, strict=True):
        _same(result, _batched(tmp_path, method, "fused", seeds=[seed], tag=f"alone{seed}")[0])
    torch_path = _batched(tmp_path, method, "torch", tag="torch")
    for (rows_f, w_f), (_, w_t) in zip(batched, torch_path, strict=True):
        assert int(rows_f[-1]["updates"]) > 20
        for key in w_t:
            torch.testing.assert_close(w_f[key], w_t[key], rtol=1e-2, atol=1e-3)


def test_agrl_train_seeds_writes_one_run_directory_per_seed(tmp_path):
    import json
    import subprocess
    import sys

    argv = ["train", "--method", "dueling", "--seeds", "0-1,5", "--episodes", "1", "--out", str(tmp_path)]
    done = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", *argv, "--no-progress", "--env", "duration=5"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    summaries = [json.loads(line) for line in done.stdout.splitlines()]
    assert [s["out"] for s in summaries] == [str(tmp_path / f"dueling-s{s}") for s in (0, 1, 5)]
    assert [json.loads((tmp_path / f"dueling-s{s}" / "run.json").read_text())["seed"] for s in (0, 1, 5)] == [0, 1, 5]
    bad = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "train", "--seeds", "3,3", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "distinct" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("method", "settings"),
    [("agrl-dsample", {}), ("agrl-shielded", {}), ("agrl", {"perturbation": "multiplicative", "gate_scale": 4.0})],
    ids=["sample-pick", "shielded", "multiplicative-lambda4"],
)
def test_new_exploration_settings_run_batched_as_they_run_alone(tmp_path, method, settings):
    """The own rule, shielded exploration and the sensitivity settings on the grids' path: the torch batch
    equals the single runs bit for bit, and the fused update trains the same settings (λ reaches its step
    through the model)."""
    from agrl_ros.checkpoint import shipped_prior_path

    prior, seeds = shipped_prior_path("lane-change"), SEEDS[:2]
    batched = _batched(tmp_path, method, "torch", seeds=seeds, prior=prior, **settings)
    for seed, result in zip(seeds, batched, strict=True):
        out = tmp_path / "single" / f"{method}-s{seed}"
        common = dict(episodes=4, env_config=ENV, max_steps=90, progress=False, tensorboard=False, prior=prior)
        train("lane-change", method, seed, out, **common, **SMALL, **settings)
        assert int(_result(out)[0][-1]["updates"]) > 20 and int(_result(out)[0][-1]["explored"]) > 0
        _same(result, _result(out))
    fused = _batched(tmp_path, method, "fused", seeds=seeds, tag="fused", prior=prior, **settings)
    for (rows_f, _), (rows_t, _) in zip(fused, batched, strict=True):
        assert int(rows_f[-1]["updates"]) == int(rows_t[-1]["updates"]) > 20
    scale = load_checkpoint(tmp_path / "fused" / f"{method}-s0" / "last.pt").model.gate.scale
    assert scale == settings.get("gate_scale", 2.0)
