"""docs/equations.md names a real function for every equation: each code name in its table resolves, so a
rename or a move that leaves the table behind fails here."""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from types import ModuleType
from typing import Any

DOC = Path(__file__).resolve().parents[2] / "docs" / "equations.md"
SHORT = ("inference", "kernel", "kan_update_kernel", "kan_update", "attribution", "models", "exploration", "agents")


def _module(name: str) -> ModuleType | None:
    for candidate in (name, f"agrl_ros.{name}"):
        try:
            return importlib.import_module(candidate)
        except ImportError:
            continue
    return None


def _resolve(name: str) -> tuple[Any, Any]:
    """``pkg.module.attr.attr`` (or the short ``kernel.attr`` for agrl_ros.kernel): the longest importable
    module prefix, then attributes; returns the object and the module or class that holds it."""
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        module = _module(".".join(parts[:cut]))
        if module is not None:
            return _walk(module, parts[cut:])
    raise LookupError(name)


def _walk(obj: Any, attrs: list[str]) -> tuple[Any, Any]:
    holder = obj
    for attr in attrs:
        holder, obj = obj, getattr(obj, attr)
    return obj, holder


def _rows() -> list[list[str]]:
    rows = [line for line in DOC.read_text().splitlines() if line.startswith("| eq.") or line.startswith("| Table")]
    rows += [line for line in DOC.read_text().splitlines() if line.startswith("| ε") or line.startswith("| RND")]
    return [re.findall(r"`([^`]+)`", row) for row in rows]


def test_every_code_name_in_the_table_resolves() -> None:
    rows = _rows()
    assert len(rows) >= 12, "the table lost its rows"
    checked = 0
    for names in rows:
        homes: list[Any] = []  # modules and classes named earlier in the row, for the bare names after them
        for name in names:
            if re.search(r"[ =/]", name):
                continue  # a command, a setting or a path, not a code name
            if name.startswith(("agrl_ros.", "sim_bridge.")) or name.split(".")[0] in SHORT:
                obj, holder = _resolve(name)
            elif name.startswith("."):
                obj, holder = _walk(homes[-1], [name[1:]])
            else:
                head = name.split(".")[0]
                owner = next((h for h in reversed(homes) if hasattr(h, head)), None)
                assert owner is not None, f"{name!r} is in no module or class its row names"
                obj, holder = _walk(owner, name.split("."))
            checked += 1
            homes += [holder, obj] if isinstance(obj, (ModuleType, type)) else [holder]
            if isinstance(holder, type):  # a method: its class's module holds the row's other bare names too
                homes.insert(0, importlib.import_module(holder.__module__))
    assert checked >= 40
