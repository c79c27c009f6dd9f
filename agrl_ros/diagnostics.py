"""What a run's exploration did (issue 20's diagnostics), from its ``exploration.npz`` and ``episodes.csv``.

Per run: how many decisions were exploratory, the entropy of the exploratory actions (in bits; log2 A is
uniform, 0 is one action always), the share of the most frequent one, how often the exploratory pick equals the
greedy action, and collisions per 1,000 decisions after exploratory and after greedy decisions.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from agrl_ros.run_log import EXPLORATION, read_rows


def action_entropy_bits(actions: np.ndarray, n_actions: int) -> float:
    """Shannon entropy (bits) of the empirical distribution of ``actions`` over ``n_actions``."""
    if len(actions) == 0:
        return float("nan")
    p = np.bincount(actions, minlength=n_actions) / len(actions)
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def exploration_stats(run: Path) -> dict[str, Any]:
    """The figures of the module docstring for one run directory."""
    meta = json.loads((run / "run.json").read_text())
    rows = read_rows(run / "episodes.csv")
    with np.load(run / EXPLORATION, allow_pickle=False) as data:
        action, greedy = data["action"].astype(np.int64), data["greedy"].astype(np.int64)
        n_actions = data["attribution_change"].shape[1] if data["attribution_change"].ndim == 2 else 0
    n_actions = max(n_actions, int(action.max()) + 1 if len(action) else 0)
    decisions = sum(int(r["steps"]) for r in rows)
    explored = len(action)
    collisions = sum(int(r["collision"]) for r in rows)
    after_explore = sum(int(r.get("collision_explored") or 0) for r in rows)
    counts = np.bincount(action, minlength=n_actions) if explored else np.zeros(n_actions, int)
    greedy_decisions = decisions - explored
    return {
        "run": str(run),
        "method": meta["method"],
        "seed": meta["seed"],
        "decisions": decisions,
        "explored": explored,
        "explored_share": explored / decisions if decisions else float("nan"),
        "entropy_bits": action_entropy_bits(action, n_actions),
        "max_entropy_bits": float(np.log2(n_actions)) if n_actions else float("nan"),
        "top_action_share": float(counts.max() / explored) if explored else float("nan"),
        "action_counts": counts.tolist(),
        "pick_is_greedy": float((action == greedy).mean()) if explored else float("nan"),
        "collisions_after_explore_per_1k": 1e3 * after_explore / explored if explored else float("nan"),
        "collisions_after_greedy_per_1k": (
            1e3 * (collisions - after_explore) / greedy_decisions if greedy_decisions else float("nan")
        ),
    }


def stats_table(stats: list[dict[str, Any]]) -> str:
    """A markdown table of ``exploration_stats`` rows."""
    head = (
        "| run | method | seed | explored | entropy (bits / max) | top action | pick = greedy "
        "| collisions / 1k explored | / 1k greedy |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    )
    lines = [head]
    for s in stats:
        lines.append(
            f"| {Path(s['run']).name} | {s['method']} | {s['seed']} "
            f"| {s['explored']} ({100 * s['explored_share']:.0f} %) "
            f"| {s['entropy_bits']:.2f} / {s['max_entropy_bits']:.2f} | {100 * s['top_action_share']:.0f} % "
            f"| {100 * s['pick_is_greedy']:.0f} % | {s['collisions_after_explore_per_1k']:.2f} "
            f"| {s['collisions_after_greedy_per_1k']:.2f} |"
        )
    return "\n".join(lines)
