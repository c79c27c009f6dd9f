"""Table 11 / Fig. 9 (paper §5.5): the pair metrics on constructed vectors, and the command on real episodes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from agrl_ros.semantic_sequence import pair_metrics


def test_pair_metrics_on_constructed_vectors():
    r = np.arange(1, 13, dtype=np.float32)
    same = pair_metrics(np.stack([r, r, r]))
    np.testing.assert_allclose(same, [0.0, 1.0, 0.0, 1.0], atol=1e-6)
    flipped = pair_metrics(np.stack([r, -r]))  # same |r| ranking: the top 5 stay, every sign flips
    np.testing.assert_allclose(flipped, [2 * np.linalg.norm(r), -1.0, 1.0, 1.0], rtol=1e-6)
    shifted = np.roll(r, 6)  # the six largest move to other features: no top-5 feature stays
    np.testing.assert_allclose(pair_metrics(np.stack([r, shifted]))[3], 0.0)


@pytest.mark.processes
def test_command_writes_table_and_figure(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "agrl_ros.cli",
            "attribution-sequence",
            "--sequences",
            "3",
            "--untrained-seeds",
            "2",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "table11.json").read_text())
    assert result["sequences"] == 3 and result["untrained_seeds"] == 2
    assert result["policy"] == "shipped: lane_change_agrl.pt"  # no checkout path in a committed output
    for kind in ("trained", "untrained"):
        stats = result[kind]
        assert stats["euclidean"]["mean"] >= 0 and -1 <= stats["cosine"]["mean"] <= 1
        assert 0 <= stats["signflip"]["mean"] <= 1 and 0 <= stats["topk"]["mean"] <= 1
        assert all(lo <= s["mean"] <= hi for s in stats.values() for lo, hi in [s["ci95"]])
    assert (tmp_path / "fig9_sequence.png").stat().st_size > 10_000
    assert "untrained (paper, one sequence)" in (tmp_path / "table11.md").read_text()
