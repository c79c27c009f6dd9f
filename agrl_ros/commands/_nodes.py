"""What the commands that start node processes (demo, fleet) say when one of them fails."""

from __future__ import annotations

from typing import Any


def last_error(log: str) -> str:
    """The node's own explanation: its last line that names an error, else its last line."""
    lines = [line for line in log.splitlines() if line.strip()]
    errors = [line for line in lines if "ERROR" in line or "Error" in line]
    return (errors or lines or ["(no output)"])[-1].strip()


def child_failure(procs: Any, label: str, code: int | None) -> str:
    """``LABEL exited with status N: its last error (log: PATH)`` for a ``NodeProcesses`` child."""
    return f"{label} exited with status {code}: {last_error(procs.log(label))} (log: {procs.log_dir / f'{label}.log'})"
