"""The benchmark commands run and end with the JSON keys their issues promise (figures are not asserted:
speed is measured by the benchmarks themselves, not by timed tests)."""

import json
import subprocess
import sys


def run_json(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "bench", *args, "--json"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_bench_decision_json():
    result = run_json("decision", "--repeats", "50", "--baseline-repeats", "20")
    for key in ("params", "decision_p50_us", "decision_p99_us", "attribution_p50_us", "baseline_attribution_p50_us"):
        assert result[key] > 0
    for key in ("supervisor_check_p50_us", "supervisor_veto_p50_us", "supervisor_check_vs_greedy_q"):
        assert result[key] > 0  # the supervisor's cost per decision (issue 24's budget), docs/benchmarks.md
    assert result["params"] == 2436


def test_bench_learner_json():
    result = run_json("learner", "--updates", "3", "--steps", "5")
    assert set(result["update_ms"]) >= {"dqn", "ddqn", "dueling", "kan-idrl"}
    assert all(v > 0 for v in result["update_ms"].values())
    assert all(v["loop"] > 0 and v["agent_only"] > 0 for v in result["decisions_per_s"].values())


def test_bench_ros_json():
    """Real processes (echo and decision nodes) and the in-process SimBridgeNode, shrunk to a few probes."""
    result = run_json("ros", "--probes", "60", "--blocks", "2", "--episodes", "2", "--duration", "5")
    for key in (
        "roundtrip_p50_ms",
        "roundtrip_p99_ms",
        "echo_p50_ms",
        "decision_inprocess_p50_ms",
        "ros_vs_inprocess",
        "ros_decisions_per_s",
        "inprocess_decisions_per_s",
    ):
        assert result[key] > 0, key
    assert len(result["ros_vs_inprocess_pairs"]) == 2
    assert result["closed_loop_steps"] >= 2  # an episode ends early only on a collision
    # the decision node's own counts say every answer was the policy's (a fallback would fail the bench)
    assert result["decision_node_status"] and result["fallbacks"] == 0 and result["rejected_maneuvers"] == 0


def test_bench_train_json():
    """agrl train and (when installed) SB3 DQN, shrunk to a few updates; SB3's absence is a line, not a failure."""
    result = run_json("train", "--decisions", "300", "--parts", "5")
    assert result["agrl_decisions_per_s"] > 0 and result["agrl_updates"] > 0
    assert result["env_step_ms"] > 0 and result["agrl_update_ms"] > 0
    if result["sb3"]:
        assert result["sb3_decisions_per_s"] > 0 and result["agrl_vs_sb3"] > 0 and result["sb3_update_ms"] > 0


def test_bench_sim_json():
    """Every scenario, the engines at one traffic size, and the vector env against plain processes, shrunk."""
    result = run_json(
        "sim",
        "--decisions",
        "2",
        "--repeats",
        "1",
        "--vehicles",
        "50",
        "--vector-decisions",
        "4",
        "--jit-decisions",
        "3",
        "--batch",
        "16",
    )
    for key in (
        "lane-change",
        "yielding",
        "merging",
        "stock_highway_v0",
        "fast_vs_stock_50",
        "jit_vs_fast",
        "jit_batch16_vs_fast",
        "jit_vs_stock_50",
        "vector_2_vs_1",
        "parallel_2_vs_1",
    ):
        assert result[key] > 0, key
    assert set(result["vector"]) == set(result["parallel"]) == {"1", "2"}
    assert result["vector_decisions"] == 4
