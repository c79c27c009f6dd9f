"""docs/examples/own_simulator.py, exactly as docs/own_simulator.md shows it, against the real decision node:
every observation it sends is decided by the policy (no fallback), and it prints one maneuver per step."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import decode_json

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "own_simulator.py"
NS = "/t_own"


def test_the_documented_simulator_is_answered_by_the_policy():
    with AgrlClient(NS, name="t_own_client") as client, NodeProcesses() as procs:
        statuses = client.collect("status")
        procs.start("decision_node", namespace=NS)
        run = subprocess.run(
            [sys.executable, str(EXAMPLE), "--ros-args", "-r", f"__ns:={NS}"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        done = lambda: bool(statuses) and decode_json(statuses[-1])["observations"] >= 5  # noqa: E731
        assert client.spin_until(done, 10.0), procs.log("decision_node")[-2000:]
        status = decode_json(statuses[-1])
    lines = run.stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == [f"step {i}" for i in range(5)], run.stdout
    assert all(line.split(": ")[1] in ("lane_left", "lane_keep", "lane_right") for line in lines)
    assert status["decisions"] == 5 and status["fallbacks"] == 0, status


def test_the_page_shows_the_file_unchanged():
    page = (EXAMPLE.parents[1] / "own_simulator.md").read_text()
    assert f"```python\n{EXAMPLE.read_text()}```" in page
