"""Start agrl nodes as separate processes and always stop them (demo, benchmark, tests). No rclpy here.

Each node runs as ``python -m agrl_ros.nodes.NAME --ros-args -p ...`` with this process's environment
(ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE), its output in a log file so a chatty node can never block
on a full pipe. ``stop`` sends SIGINT (rclpy's clean shutdown), then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from msg_spec import DEFAULT_NAMESPACE

MODULES = {
    "decision_node": "agrl_ros.nodes.decision_node",
    "sim_bridge_node": "agrl_ros.nodes.sim_bridge_node",
    "trainer_node": "agrl_ros.nodes.trainer_node",
    "recorder_node": "agrl_ros.nodes.recorder_node",
    "echo_node": "agrl_ros.nodes.echo_node",
}


def ensure_ros_env(domain_seed: int | None = None) -> dict[str, str]:
    """Keep discovery on loopback and give this run its own DDS domain unless the caller chose one.

    Children started afterwards inherit both, so a demo or benchmark never talks to a robot's ROS graph
    and two runs at once never hear each other.
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    seed = os.getpid() if domain_seed is None else domain_seed
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + seed % 100))
    return {k: os.environ[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")}


def ros_args(params: dict[str, Any], namespace: str | None = None, remap: dict[str, str] | None = None) -> list[str]:
    """``["--ros-args", "-r", "__ns:=/agrl", "-r", "from:=to", "-p", "name:=value", ...]`` with every value
    written as YAML that rcl reads back with the right type (a string becomes a JSON string literal, so one
    holding JSON or ``:`` stays a string)."""
    out = ["--ros-args"]
    if namespace:
        out += ["-r", f"__ns:={namespace}"]
    for source, target in (remap or {}).items():
        out += ["-r", f"{source}:={target}"]
    for name, value in params.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, (int, float)):
            text = repr(value)
        elif isinstance(value, (list, tuple)):
            text = json.dumps([str(v) for v in value])
        else:
            text = json.dumps(str(value))
        out += ["-p", f"{name}:={text}"]
    return out


class NodeProcesses:
    """A set of node processes; use as a context manager so they are stopped whatever happens."""

    def __init__(self, log_dir: str | Path | None = None) -> None:
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="agrl-nodes-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(
        self,
        name: str,
        params: dict[str, Any] | None = None,
        label: str | None = None,
        namespace: str = DEFAULT_NAMESPACE,
        remap: dict[str, str] | None = None,
    ) -> subprocess.Popen:
        """Start node ``name`` in ``namespace`` (its topics are relative) with ``remap`` rules and parameters."""
        label = label or name
        log = (self.log_dir / f"{label}.log").open("wb")
        cmd = [sys.executable, "-m", MODULES[name], *ros_args(params or {}, namespace, remap)]
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
        log.close()  # the child holds its own descriptor
        self.procs[label] = proc
        return proc

    def log(self, label: str) -> str:
        path = self.log_dir / f"{label}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait(self, label: str, timeout: float) -> int | None:
        try:
            return self.procs[label].wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, label: str, grace: float = 5.0) -> int | None:
        proc = self.procs[label]
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if proc.poll() is not None:
                break
            proc.send_signal(sig)
            try:
                proc.wait(grace if sig != signal.SIGKILL else None)
            except subprocess.TimeoutExpired:
                continue
        return proc.returncode

    def stop_all(self) -> None:
        for label in reversed(list(self.procs)):
            self.stop(label)

    def __enter__(self) -> NodeProcesses:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
