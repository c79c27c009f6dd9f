"""``agrl sweep`` with ``[variants]``: a method with settings of its own, under a name of its own, beside the
method's own runs (and apart from them in the report); a variant's prior from several source runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agrl_ros.checkpoint import load_checkpoint, load_prior
from agrl_ros.report.runs import check_runs, find_runs, group
from agrl_ros.sweep import GridError, batch_key, load_grid

GRID = """
out = "grid"
scenarios = ["lane-change"]
methods = ["agrl", "agrl-lambda1", "agrl-pooled"]
seeds = [0]
eval_episodes = 1
checkpoint_every = 1
batch_seeds = 2

[budget.lane-change]
episodes = 1
max_steps = 20

[prior]
method = "kan-idrl"
seed = 0
states = 10

[variants.agrl-lambda1]
method = "agrl"
train = { gate_scale = 1.0, perturbation = "multiplicative" }

[variants.agrl-pooled]
method = "agrl"
prior = { seeds = [0, 1], states = 15 }

[env]
duration = 12

[train]
buffer_size = 500
batch_size = 8
learning_starts = 8
"""


def test_variants_are_runs_of_their_method_with_their_settings_and_prior(tmp_path: Path) -> None:
    grid_file = tmp_path / "g.toml"
    grid_file.write_text(GRID)
    grid = load_grid(grid_file)
    folder = tmp_path / "grid" / "lane-change"
    by_name = {r.name: r for r in grid.runs}
    assert list(by_name) == [
        "lane-change/kan-idrl-s0",
        "lane-change/kan-idrl-s1",  # the pooled prior's second source: a run of its own, before its users
        "lane-change/agrl-s0",
        "lane-change/agrl-lambda1-s0",
        "lane-change/agrl-pooled-s0",
    ]
    plain, varied, pooled = (by_name[f"lane-change/{n}-s0"] for n in ("agrl", "agrl-lambda1", "agrl-pooled"))
    assert (plain.method, plain.variant, plain.train["batch_size"]) == ("agrl", "", 8)
    assert (varied.method, varied.variant, varied.out) == ("agrl", "agrl-lambda1", folder / "agrl-lambda1-s0")
    assert varied.train == {**plain.train, "gate_scale": 1.0, "perturbation": "multiplicative"}
    assert plain.prior == varied.prior == folder / "prior.pt"
    assert pooled.prior == folder / "prior-kan-idrl-s0-1-m15.pt" and pooled.train == plain.train
    assert grid.priors["lane-change"][:3] == ((folder / "kan-idrl-s0",), folder / "prior.pt", 10)
    assert grid.variant_priors == {pooled.prior: ("lane-change", (folder / "kan-idrl-s0", folder / "kan-idrl-s1"), 15)}
    assert len({batch_key(r) for r in (plain, varied, pooled)}) == 3, "a variant never shares its method's batch"

    bad = {
        "not in methods": GRID.replace('"agrl-lambda1", ', ""),
        "needs method": GRID.replace('method = "agrl"\ntrain', 'method = "ppo"\ntrain'),
        "gate_scale": GRID.replace("gate_scale = 1.0", "gate_scale = 0.0"),
        "perturbation": GRID.replace('"multiplicative"', '"relative"'),
        "named apart": GRID.replace("agrl-lambda1", "dueling"),
        "uses no prior": GRID.replace('method = "agrl"\nprior', 'method = "kan-idrl"\nprior'),
        "prior settings": GRID.replace("seeds = [0, 1], states", "seedz = [0, 1], states"),
        "at least 1 per source": GRID.replace("states = 15", "states = 1"),
    }
    for message, text in bad.items():
        grid_file.write_text(text)
        with pytest.raises(GridError, match=message):
            load_grid(grid_file)


@pytest.mark.processes
def test_a_grid_with_variants_trains_reports_and_keeps_them_apart(tmp_path: Path) -> None:
    (tmp_path / "g.toml").write_text(GRID)
    done = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "sweep", "g.toml", "--workers", "2", "--no-report"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "5/5 runs finished, 0 failed" in done.stdout
    folder = tmp_path / "grid" / "lane-change"
    meta = {n: json.loads((folder / f"{n}-s0" / "run.json").read_text()) for n in ("agrl", "agrl-lambda1")}
    assert meta["agrl"]["method"] == "agrl" and "variant_of" not in meta["agrl"]
    assert (meta["agrl-lambda1"]["method"], meta["agrl-lambda1"]["variant_of"]) == ("agrl-lambda1", "agrl")
    assert meta["agrl-lambda1"]["overrides"]["perturbation"] == "multiplicative"
    assert load_checkpoint(folder / "agrl-lambda1-s0" / "last.pt").model.gate.scale == 1.0
    assert load_checkpoint(folder / "agrl-s0" / "last.pt").model.gate.scale == 2.0
    pooled = load_prior(folder / "prior-kan-idrl-s0-1-m15.pt")
    assert pooled.extra["states_per_checkpoint"] == [8, 7] and pooled.extra["n_states"] == 15
    assert not torch.equal(pooled.importance, load_prior(folder / "prior.pt").importance)
    pooled_run = json.loads((folder / "agrl-pooled-s0" / "run.json").read_text())
    assert pooled_run["prior"] == str(folder / "prior-kan-idrl-s0-1-m15.pt")
    runs = find_runs([folder / f"{n}-s0" for n in ("agrl", "agrl-lambda1", "agrl-pooled")])
    check_runs(runs)  # one method and seed twice would be refused: the variants are not AGRL's seed 0 again
    assert sorted(key.method for key in group(runs)) == ["agrl", "agrl-lambda1", "agrl-pooled"]
