"""The documented Python examples run as written and print what their docs say they print: docs/sb3.md
(Gymnasium's "module:id" make without an import, and SB3 on it) and README.md's "From Python" block."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.processes  # each example runs in its own interpreter (no sim_bridge imported before it)


def _python_block(doc: Path, after: str = "") -> str:
    text = doc.read_text()
    return re.search(r"```python\n(.*?)```", text[text.index(after) :], re.DOTALL).group(1)


def _run(code: str) -> str:
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def test_the_sb3_example_runs() -> None:
    pytest.importorskip("stable_baselines3")
    out = _run(_python_block(ROOT / "docs" / "sb3.md"))
    assert out.splitlines()[0] == "200 24.0" and "(R_th 24.0)" in out


def test_the_readme_example_prints_what_the_readme_says() -> None:
    readme = ROOT / "README.md"
    out = _run(_python_block(readme, after="## From Python")).strip()
    assert out.startswith("return "), out
    assert f"It prints `{out}`" in readme.read_text(), f"README.md should quote the example's output: {out}"
