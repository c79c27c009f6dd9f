"""Ctrl-C while a node is still importing ends it silently by SIGINT (status -2, 130 in a shell): it used to print
the traceback of a KeyboardInterrupt raised inside whichever import was running (torch's, say)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path


def _mapped(pid: int, library: str) -> bool:
    try:
        return library in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def test_sigint_during_imports_ends_the_node_silently():
    # SIGINT's default action as a terminal gives it: a test run from a background shell inherits SIG_IGN
    proc = subprocess.Popen(
        [sys.executable, "-m", "agrl_ros.nodes.decision_node"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        # torch's shared library is mapped early in its import, and the decision node imports it at module level
        deadline = time.monotonic() + 60
        while not _mapped(proc.pid, "libtorch") and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert proc.poll() is None, "the node ended before torch was loaded"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    # -2: it was still importing (0 would mean it had reached run_node, whose shutdown is tested elsewhere)
    assert proc.returncode == -signal.SIGINT, (proc.returncode, out)
    assert out.strip() == "", out


def test_sigint_mid_episode_stops_the_bridge_and_its_maneuver_thread_cleanly():
    """The bridge takes maneuvers on a thread of its own (issue 23: its loop makes no DDS call while an episode
    runs). SIGINT in the middle of an episode, while that thread waits on the maneuver's wait set and the loop on
    its Event, must end the bridge with status 0: the thread is joined before run_node frees the wait set."""
    from agrl_ros.nodes.client import AgrlClient
    from agrl_ros.nodes.processes import NodeProcesses

    ns = "/t_bridge_sigint"
    with AgrlClient(ns, name="t_bridge_sigint_client") as client, NodeProcesses() as procs:
        steps = client.collect("step")
        procs.start("decision_node", namespace=ns)
        bridge = procs.start(
            "sim_bridge_node", {"episodes": 0, "env": '{"road_engine": "fast"}'}, label="bridge", namespace=ns
        )
        assert client.spin_until(lambda: len(steps) >= 30, 180.0), procs.log("bridge")[-2000:]
        bridge.send_signal(signal.SIGINT)
        code = bridge.wait(30)
    log = procs.log("bridge")
    assert code == 0 and "Traceback" not in log, (code, log[-2000:])
