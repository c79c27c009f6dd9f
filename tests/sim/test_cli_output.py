"""What the commands print: a fast name list, "did you mean", eval's rates with counts, bars that end at their total."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from tqdm import tqdm

from agrl_ros.cli import main as agrl
from agrl_ros.commands.eval import format_metrics
from agrl_ros.commands.fleet import advance


@pytest.mark.processes
def test_the_name_list_imports_no_command() -> None:
    code = (
        "import sys; from agrl_ros.cli import main; main(['--help']);"
        "print([m for m in sys.modules if m.startswith('agrl_ros.commands.') or m in ('torch', 'numpy', 'rclpy')])"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.strip().endswith("[]"), result.stdout[-500:]
    rows = [line for line in result.stdout.splitlines() if line.startswith("  ")]
    assert any(line.split()[0] == "train" and "Train one method on one scenario" in line for line in rows)
    assert len({len(line) - len(line[2:].split(maxsplit=1)[1]) for line in rows}) == 1  # one column for the text


@pytest.mark.parametrize(("argv", "hint"), [(["trian"], "'train'"), (["bench", "decison"], "'decision'")])
def test_a_mistyped_name_gets_a_suggestion(argv, hint, capsys: pytest.CaptureFixture[str]) -> None:
    assert agrl(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"did you mean {hint}?" in err[0], err


def test_eval_text_gives_rates_with_counts() -> None:
    def metric(mean: float, std: float = 0.0) -> dict:
        return {"mean": mean, "std": std}

    metrics = {k: metric(1.5, 0.25) for k in ("return", "avg_speed", "safety_cost", "comfort_cost", "merge_cost")}
    result = {"episodes": 20, "metrics": {**metrics, "success": metric(1.0), "collision": metric(0.05, 0.22)}}
    result["metrics"]["steps"] = metric(200.0)
    text = format_metrics(result)
    assert "success rate    100.0 %  (20 of 20)" in text and "collision rate    5.0 %  (1 of 20)" in text
    assert "± 0.0000 %" not in text and "return          1.50 ± 0.25" in text


def test_the_fleet_bar_ends_at_its_count() -> None:
    out = io.StringIO()
    bar = tqdm(total=300, file=out, disable=False)
    for received in (120, 300, 361):
        advance(bar, received)
    assert (bar.n, bar.total) == (361, 361)
    bar.close()
    assert "361/361" in out.getvalue() and "361/300" not in out.getvalue()


@pytest.mark.processes
def test_a_closed_pipe_is_no_traceback() -> None:
    """``agrl --help | head -1``: the reader goes away early; the command stops without a traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "agrl_ros.cli", "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )
    proc.stdout.close()  # nothing will read what it prints
    err = proc.stderr.read().decode()
    assert proc.wait(60) in (0, 141) and "Traceback" not in err, err
