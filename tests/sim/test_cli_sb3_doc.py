"""docs/sb3.md's example runs as written: Gymnasium's "module:id" make without an import, and SB3 on it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "sb3.md"

pytestmark = pytest.mark.processes  # the example runs in its own interpreter (no sim_bridge imported before it)


def test_the_sb3_example_runs() -> None:
    pytest.importorskip("stable_baselines3")
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.DOTALL).group(1)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines()[0] == "200 24.0" and "(R_th 24.0)" in result.stdout
