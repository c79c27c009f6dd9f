"""Run directories as the report reads them: finding, loading, checking and grouping them.

A run directory holds ``run.json`` and ``episodes.csv`` (``agrl_ros.training``) and, once evaluated, ``eval.json``.
Runs are pooled over seeds per (scenario, method, label); ``check_runs`` refuses what would pool unlike runs.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from agrl_ros.hyperparams import METHODS


@dataclass
class Run:
    path: Path
    scenario: str
    method: str
    seed: int
    rows: list[dict[str, float]]
    eval: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    label: str = ""  # the source it was found under (``--label``): runs of different labels are never pooled

    @property
    def budget(self) -> tuple[int | None, int | None]:
        """(episodes, max_steps) the run was started with (run.json)."""
        episodes, max_steps = self.meta.get("episodes"), self.meta.get("max_steps")
        return (None if episodes is None else int(episodes)), (None if max_steps is None else int(max_steps))

    @property
    def finished(self) -> bool:
        """Whether the run reached its budget: all its episodes, or its decision cap (the episode that crosses the
        cap is played to its end). A run without a budget in run.json counts as finished."""
        episodes, max_steps = self.budget
        if episodes is None or len(self.rows) >= episodes:
            return True
        return max_steps is not None and bool(self.rows) and self.rows[-1]["total_steps"] >= max_steps

    def column(self, key: str) -> np.ndarray:
        return np.array([r[key] for r in self.rows], dtype=np.float64)


def load_run(path: Path) -> Run:
    meta = json.loads((path / "run.json").read_text())
    with (path / "episodes.csv").open(newline="") as f:
        rows = [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()} for r in csv.DictReader(f)]
    ev = json.loads((path / "eval.json").read_text()) if (path / "eval.json").exists() else None
    return Run(path, meta["scenario"], meta["method"], int(meta["seed"]), rows, ev, meta)


class ReportError(ValueError):
    """Runs that cannot be reported together; the message names them and what to do."""


def find_runs(dirs: Sequence[str | Path], labels: Sequence[str] | None = None) -> list[Run]:
    """Every run directory (one holding run.json and episodes.csv) at or below ``dirs``.

    ``labels`` (one per dir) keeps the runs found under each dir apart from the others': they are grouped,
    tabled and plotted under their label. A run found under two dirs belongs to the first.
    """
    if labels is not None and len(labels) != len(dirs):
        raise ReportError(f"{len(labels)} labels for {len(dirs)} directories: give one label per directory")
    found: dict[Path, Run] = {}
    for i, d in enumerate(map(Path, dirs)):
        for run_json in [d / "run.json", *sorted(d.rglob("run.json"))]:
            if run_json.exists() and (run_json.parent / "episodes.csv").exists():
                run = load_run(run_json.parent)
                run.label = labels[i] if labels is not None else ""
                if run.rows:  # a run that has not finished an episode yet has nothing to report
                    found.setdefault(run_json.parent.resolve(), run)
    return list(found.values())


def _budget_text(budget: tuple[int | None, int | None]) -> str:
    episodes, max_steps = budget
    return f"{episodes} episodes" + (f" / {max_steps} decisions" if max_steps is not None else "")


def check_runs(runs: Sequence[Run]) -> None:
    """Refuse what would pool unlike runs: one (method, seed) twice, or unequal budgets within a scenario.

    Both are checked per label, so runs kept apart with ``--label`` may repeat seeds and differ in budget.
    """
    seen: dict[tuple[str, str, str, int], Run] = {}
    for run in runs:
        key = (run.label, run.scenario, run.method, run.seed)
        if key in seen:
            raise ReportError(
                f"{seen[key].path} and {run.path} are both {run.method} seed {run.seed} on {run.scenario}: "
                "report them apart (--label, one per directory) or leave one out"
            )
        seen[key] = run
    first: dict[tuple[str, str], Run] = {}
    for run in runs:
        other = first.setdefault((run.label, run.scenario), run)
        if other.budget != run.budget:
            raise ReportError(
                f"{run.scenario}: {other.path} ran {_budget_text(other.budget)}, {run.path} "
                f"{_budget_text(run.budget)}: compare equal budgets, or report them apart (--label)"
            )


DONE = "done.json"  # agrl sweep writes it last, after eval.json: the grid's run is trained and evaluated


def split_unfinished(runs: Sequence[Run], require_done: bool = False) -> tuple[list[Run], list[Run]]:
    """(finished, unfinished) runs: a run still under way must never be pooled with finished seeds of its method.

    ``require_done``: a grid's run counts as finished only with its ``done.json`` (trained to its budget and
    evaluated), so a method whose seeds are still being evaluated is not reported on part of them.
    """
    done = [r for r in runs if r.finished and (not require_done or (r.path / DONE).exists())]
    ids = {id(r) for r in done}
    return done, [r for r in runs if id(r) not in ids]


def coverage(runs: Sequence[Run], unfinished: Sequence[Run], expected: Sequence[tuple[str, str, int]] = ()) -> str:
    """Markdown: per scenario and method, the seeds reported, those left out as unfinished (with their episodes so
    far) and, given the ``expected`` (scenario, method, seed) of a grid, those with no run at all."""
    cells: dict[tuple[str, str], dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        cells[run.scenario, run.method]["reported"].append(str(run.seed))
    for run in unfinished:
        if run.finished:  # trained to its budget, waiting for its evaluation (no done.json yet)
            cells[run.scenario, run.method]["unevaluated"].append(str(run.seed))
        else:
            cells[run.scenario, run.method]["unfinished"].append(f"{run.seed} ({len(run.rows)}/{run.budget[0]} ep)")
    have = {(r.scenario, r.method, r.seed) for r in [*runs, *unfinished]}
    for scenario, method, seed in expected:
        if (scenario, method, seed) not in have:
            cells[scenario, method]["missing"].append(str(seed))
    for scenario, method in dict.fromkeys((s, m) for s, m, _ in expected):
        cells[scenario, method]  # a method of the grid with nothing at all still gets its row
    order = list(METHODS)
    lines = [
        "| Scenario | Method | Reported seeds | Unfinished (left out) | Missing |",
        "| --- | --- | --- | --- | --- |",
    ]
    for (scenario, method), by in sorted(
        cells.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]) if kv[0][1] in order else 99)
    ):
        reported = by["reported"]
        lines.append(
            f"| {scenario} | {label(method)} | {len(reported)}"
            + (f": {_seed_ranges(reported)}" if reported else "")
            + f" | {_unfinished_text(by['unfinished'], by['unevaluated'])} | {_seed_ranges(by['missing']) or '—'} |"
        )
    return "\n".join(lines) + "\n"


def _unfinished_text(training: Sequence[str], unevaluated: Sequence[str]) -> str:
    parts = list(training) + ([f"{_seed_ranges(unevaluated)} (trained, not evaluated yet)"] if unevaluated else [])
    return ", ".join(parts) or "—"


def _seed_ranges(seeds: Sequence[str]) -> str:
    """'0-3, 7' for seeds 0, 1, 2, 3, 7."""
    values = sorted({int(s) for s in seeds})
    parts: list[tuple[int, int]] = []
    for v in values:
        if parts and parts[-1][1] == v - 1:
            parts[-1] = (parts[-1][0], v)
        else:
            parts.append((v, v))
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in parts)


def load_references(dirs: Sequence[str | Path]) -> dict[str, dict[str, dict[str, Any]]]:
    """Reference-policy eval files (``agrl headroom --out``, ``agrl eval --policy --out``): scenario → policy → eval."""
    found: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for d in map(Path, dirs):
        for path in sorted(d.glob("*.json")) if d.is_dir() else [d]:
            data = json.loads(path.read_text())
            if isinstance(data, dict) and "policy" in data and "metrics" in data:
                found[data["scenario"]][data["policy"]] = data
    return dict(found)


class GroupKey(NamedTuple):
    scenario: str
    method: str
    label: str = ""

    @property
    def title(self) -> str:
        """The method's name in tables and legends, with its label when it has one."""
        return f"{label(self.method)} ({self.label})" if self.label else label(self.method)


def group(runs: Sequence[Run]) -> dict[GroupKey, list[Run]]:
    """Runs of one scenario, method and label: the seeds that a table row or a curve averages over."""
    groups: dict[GroupKey, list[Run]] = defaultdict(list)
    order = list(METHODS)
    labels = list(dict.fromkeys(r.label for r in runs))
    for run in sorted(
        runs,
        key=lambda r: (
            r.scenario,
            order.index(r.method) if r.method in order else 99,
            labels.index(r.label),
            r.seed,
        ),
    ):
        groups[GroupKey(run.scenario, run.method, run.label)].append(run)
    return groups


def label(method: str) -> str:
    return METHODS[method].label if method in METHODS else method
