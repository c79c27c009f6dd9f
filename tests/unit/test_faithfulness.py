"""The faithfulness measures (agrl_ros.faithfulness) on constructed cases where the answer is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agrl_ros.faithfulness import (
    METHODS,
    average_ranks,
    evaluate,
    explainer,
    markdown_table,
    mean_spearman,
    perturbation_curve,
    randomised_copy,
    zero_input_figures,
)
from agrl_ros.models import PAEKAN

NAMES = [
    f"{slot}.{f}"
    for slot in ("ego", "leader", "l1", "l2", "r1", "r2")
    for f in ("presence", "x", "y", "vx", "vy", "ax")
]


def model_and_states(n: int = 24) -> tuple[PAEKAN, torch.Tensor]:
    torch.manual_seed(0)
    model = PAEKAN(36, 3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    states = torch.rand(n, 36) * 2 - 1
    states[:, 0] = 1.0  # the ego is present
    states[: n // 2, 12:24] = 0.0  # two absent vehicles in half the states
    return model.eval(), states


def test_deletion_and_insertion_curves_follow_the_order_given():
    model, states = model_and_states(6)
    target = model(states).argmax(1)
    relevance = torch.zeros_like(states)
    relevance[:, 5], relevance[:, 2] = 2.0, 1.0  # feature 5 first, then 2
    deletion = perturbation_curve(model, states, relevance, target, steps=36)
    insertion = perturbation_curve(model, states, relevance, target, steps=36, insertion=True)
    rows = torch.arange(6)
    with torch.no_grad():
        q = model(states)[rows, target]
        zero = model(torch.zeros_like(states))[rows, target]
        first = states.clone()
        first[:, 5] = 0.0
        two = first.clone()
        two[:, 2] = 0.0
        inserted = torch.zeros_like(states)
        inserted[:, 5] = states[:, 5]
        torch.testing.assert_close(deletion[:, 1], q - model(first)[rows, target])
        torch.testing.assert_close(deletion[:, 2], q - model(two)[rows, target])
        torch.testing.assert_close(insertion[:, 1], model(inserted)[rows, target] - zero)
    assert (deletion[:, 0] == 0).all() and (insertion[:, 0] == 0).all()
    torch.testing.assert_close(deletion[:, -1], q - zero)  # everything deleted is the zero input
    torch.testing.assert_close(insertion[:, -1], q - zero)  # everything inserted is the state


def test_occlusion_first_deletion_is_its_largest_relevance():
    model, states = model_and_states()
    target = model(states).argmax(1)
    relevance = explainer(model, "occlusion", NAMES)(states, target)
    deletion = perturbation_curve(model, states, relevance, target, steps=3)
    torch.testing.assert_close(deletion[:, 1], relevance.max(1).values, atol=1e-5, rtol=1e-5)


def test_zero_input_figures_on_constructed_relevance():
    states = torch.tensor([[0.0, 1.0, 0.0], [0.5, 0.0, 0.2]])
    relevance = torch.tensor([[3.0, -1.0, 0.0], [1.0, 0.0, -1.0]])
    share, top = zero_input_figures(states, relevance)
    assert share == pytest.approx(3.0 / 6.0) and top == pytest.approx(0.5)


def test_spearman_with_ties_and_masks():
    np.testing.assert_array_equal(average_ranks(np.array([3.0, 1.0, 1.0, 2.0])), [3.0, 0.5, 0.5, 2.0])
    a = np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0], [5.0, 5.0, 5.0, 5.0]])
    b = np.array([[10.0, 20.0, 30.0, 40.0], [4.0, 3.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0]])
    assert mean_spearman(a, b) == pytest.approx(0.0)  # +1 and −1; the constant row is skipped
    keep = np.array([[True] * 4, [True, True, False, False], [True] * 4])
    assert mean_spearman(a[:2], b[:2], keep[:2]) == pytest.approx(0.0)
    assert mean_spearman(a[:1], b[:1]) == pytest.approx(1.0)


def test_rules_on_absent_vehicles_and_the_randomised_copy():
    model, states = model_and_states()
    target = model(states).argmax(1)
    paper = explainer(model, "lrp", NAMES)(states, target)
    by_reference = explainer(model, "lrp-ref", NAMES)(states, target)
    absent = states == 0
    assert (by_reference[absent] == 0).all() and (paper[absent] != 0).any()
    other = randomised_copy(model, seed=1)
    assert other.config == model.config
    assert not torch.equal(other.shared.spline_weight, model.shared.spline_weight)
    with pytest.raises(ValueError, match="unknown attribution method"):
        explainer(model, "saliency", NAMES)


def test_evaluate_reports_every_method_and_the_table_names_them():
    model, states = model_and_states(8)
    report = evaluate(model, states.numpy(), NAMES, steps=4)
    assert list(report["methods"]) == list(METHODS) and report["deletion_steps"] == 4
    for name, s in report["methods"].items():
        assert np.isfinite([s["deletion_aopc"], s["insertion_aopc"], s["infidelity"]]).all()
        assert len(s["deletion_curve"]) == 5
        assert (s["randomisation_spearman"] is None) == (name == "random")
        shares = [share for _, share in s["top_features"]]
        assert shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 1
        assert {feature for feature, _ in s["top_features"]} <= set(NAMES)
    assert report["methods"]["lrp-ref"]["zero_abs_share"] == 0.0
    assert report["residual"]["lrp-ref"]["max"] < 1e-4
    x0 = torch.zeros(1, 36)
    x0[0, 0] = 1.0
    np.testing.assert_allclose(report["reference_q"], model(x0)[0].detach().numpy(), rtol=1e-6)
    exploration = report["exploration"]
    assert 0 <= exploration["same_pick"] <= 1 and exploration["lrp"]["median_max_attribution_change"] > 0
    table = markdown_table(report)
    assert table.count("\n") == len(METHODS) + 1 and "| random order |" in table
