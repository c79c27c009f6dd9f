"""rliable aggregation: IQM against its definition, P(X > Y) on runs that dominate, normalisation by references."""

import numpy as np
import scipy.stats

from agrl_ros.report.aggregate import aggregate, collision_matrices, normalised_scores, score_matrices, write_aggregate
from agrl_ros.report.runs import Run


def test_iqm_and_probability_of_improvement():
    rng = np.random.default_rng(0)
    good, bad = rng.normal(1.0, 0.05, (8, 3)), rng.normal(0.5, 0.05, (8, 3))
    result = aggregate({"agrl": good, "dueling": bad}, reps=300)
    iqm = result["methods"]["agrl"]["iqm"]
    assert np.isclose(iqm["value"], scipy.stats.trim_mean(good.ravel(), 0.25))
    assert iqm["ci95"][0] <= iqm["value"] <= iqm["ci95"][1]
    assert result["probability_of_improvement"]["agrl,dueling"]["value"] > 0.99
    assert result["methods"]["dueling"]["optimality_gap"]["value"] > 0.4


def _run(method, seed, ret):
    return Run(None, "lane-change", method, seed, [], {"metrics": {"return": {"mean": ret}}})


def test_scores_are_normalised_by_random_and_expert():
    refs = {"lane-change": {p: {"metrics": {"return": {"mean": r}}} for p, r in (("random", 10.0), ("expert", 30.0))}}
    scores = normalised_scores([_run("agrl", 0, 30.0), _run("agrl", 1, 20.0), _run("dueling", 0, 10.0)], refs)
    np.testing.assert_allclose(scores["agrl"]["lane-change"], [1.0, 0.5])
    matrices, scenarios = score_matrices(scores)
    assert scenarios == ["lane-change"] and matrices["agrl"].shape == (2, 1) and matrices["dueling"].shape == (1, 1)


def test_focus_pairs_collisions_and_single_runs(tmp_path):
    refs = {"lane-change": {p: {"metrics": {"return": {"mean": r}}} for p, r in (("random", 0.0), ("expert", 10.0))}}

    def run(method, seed, ret, collisions):
        rows = [{"collision": 1.0}] * collisions + [{"collision": 0.0}] * 3
        return Run(None, "lane-change", method, seed, rows, {"metrics": {"return": {"mean": ret}}})

    runs = [run("agrl", s, 9.0 + 0.1 * s, 1 + s % 2) for s in range(4)]
    runs += [run("agrl-wo-ase", s, 8.0 + 0.1 * s, 5 + s) for s in range(4)]
    runs += [run("agrl-topk", s, 7.0 - 0.1 * s, 3) for s in range(3)] + [run("kan-idrl", 0, 10.0, 0)]
    np.testing.assert_array_equal(collision_matrices(runs, ["lane-change"])["agrl"].ravel(), [-1, -2, -1, -2])
    text = write_aggregate(runs, refs, tmp_path, focus="agrl", reps=200)
    result = __import__("json").loads((tmp_path / "aggregate.json").read_text())
    assert result["left_out"] == ["kan-idrl"] and "kan-idrl" not in result["methods"]  # one run has no spread
    assert sorted(result["probability_of_improvement"]) == ["agrl,agrl-topk", "agrl,agrl-wo-ase"]  # AGRL vs each
    fewer = result["training_collisions"]["probability_of_improvement"]["agrl,agrl-wo-ase"]["value"]
    assert fewer == 1.0  # every AGRL run crashed less than every w/o-ASE run
    assert "| AGRL | 4 | 1.5 [" in text and (tmp_path / "profiles.png").exists()
