"""rliable aggregation: IQM against its definition, P(X > Y) on runs that dominate, normalisation by references."""

import numpy as np
import scipy.stats

from agrl_ros.report.aggregate import aggregate, normalised_scores, score_matrices
from agrl_ros.report.runs import Run


def test_iqm_and_probability_of_improvement():
    rng = np.random.default_rng(0)
    good, bad = rng.normal(1.0, 0.05, (8, 3)), rng.normal(0.5, 0.05, (8, 3))
    result = aggregate({"agrl": good, "dueling": bad})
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
