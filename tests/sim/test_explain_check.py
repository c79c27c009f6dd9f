"""``agrl explain-check`` on the shipped lane-change policy driving the real scenario env (a few seconds)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agrl_ros.checkpoint import shipped_policy_path
from agrl_ros.cli import main
from agrl_ros.faithfulness import METHODS


def test_explain_check_writes_the_report_table_and_curves(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "faith" / "lc"
    assert main(["explain-check", "--states", "20", "--out", str(out), "--json"]) == 0
    printed = capsys.readouterr().out
    report = json.loads(printed.strip().splitlines()[-1])
    assert json.loads((tmp_path / "faith" / "lc.json").read_text()) == report
    assert report["states"] == 20 and report["scenario"] == "lane-change"
    assert list(report["methods"]) == list(METHODS)
    assert (tmp_path / "faith" / "lc.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (tmp_path / "faith" / "lc.md").read_text()
    assert "| LRP-KAN, reference point (empty road) |" in table and "Issue 25's targets" in table
    m = report["methods"]
    for name, scores in m.items():
        assert len(scores["deletion_curve"]) == report["deletion_steps"] + 1 and scores["deletion_curve"][0] == 0.0
        assert (scores["sensitivity_max"] is None) == (name == "random")
    # occlusion's relevance is each feature's own deletion, so its first deletion is its largest relevance > 0
    assert m["occlusion"]["deletion_first"] > 0 and m["occlusion"]["deletion_aopc"] > m["random"]["deletion_aopc"]
    # the reference rule gives absent (zero) inputs nothing: none of |R| and never the top feature
    assert report["zero_input_share"] > 0.1
    assert m["lrp-ref"]["zero_abs_share"] == 0.0 and m["lrp-ref"]["top_is_zero"] == 0.0
    assert m["lrp"]["zero_abs_share"] > 0.0, "the paper's rule hands zero inputs relevance (phi(0) != 0)"
    assert report["targets"]["top_zero_met"] and set(report["residual"]) == {"lrp", "lrp-ref"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--states", "0"], "--states: 0 is below the minimum 1"),
        (["--scenario", "merging", "--checkpoint", str(shipped_policy_path("lane-change"))], "not a merging one"),
        (["--checkpoint", "/nonexistent.pt"], "/nonexistent.pt"),
    ],
)
def test_explain_check_mistakes_are_one_line(args: list[str], message: str, capsys: pytest.CaptureFixture[str]):
    try:
        code = main(["explain-check", *args])
    except SystemExit as exit:  # an option argparse refuses exits from the parser
        code = exit.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
