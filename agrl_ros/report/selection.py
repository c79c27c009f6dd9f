"""Choosing the policy to ship on validation episodes, then reporting it on test episodes that played no part.

Candidates are run directories with a committed checkpoint (``last.pt``). Each is played greedily on
``validation`` episodes of ``evaluation.run_episodes``'s validation split (reset with ``seeds.validation_seed``);
the one with the highest mean return wins (a tie: the fewer collisions, then the lower seed). Only the winner,
and the scenario's expert, are then played on ``test`` episodes of the test split (``seeds.held_out_seed``: the
episodes of ``agrl eval`` and of every ``eval.json``). The two seed sets are disjoint by construction
(``seeds``'s ranges); ``select`` checks it and records the seeds each phase reset with, so a reader can check it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agrl_ros.evaluation import SPLITS, run_episodes, summarise


@dataclass(frozen=True)
class Candidate:
    checkpoint: Path
    scenario: str
    method: str
    seed: int  # the training run's seed
    env_config: dict[str, Any]  # the scenario config it was trained on (run.json), e.g. the road engine


def find_candidates(dirs: Sequence[str | Path], method: str | None = None) -> list[Candidate]:
    """Every run directory at or below ``dirs`` with run.json and last.pt (of ``method`` when given)."""
    found: dict[Path, Candidate] = {}
    for d in map(Path, dirs):
        for ckpt in [d / "last.pt", *sorted(d.rglob("last.pt"))]:
            meta_path = ckpt.parent / "run.json"
            if not (ckpt.exists() and meta_path.exists()):
                continue
            meta = json.loads(meta_path.read_text())
            if method is None or meta["method"] == method:
                found.setdefault(
                    ckpt.resolve(),
                    Candidate(ckpt, meta["scenario"], meta["method"], int(meta["seed"]), meta.get("env_config") or {}),
                )
    return sorted(found.values(), key=lambda c: (c.method, c.seed, str(c.checkpoint)))


def choose(scores: Sequence[dict[str, Any]]) -> int:
    """Index of the best candidate by validation mean return; ties: fewer collisions, then the lower training seed.

    ``scores``: per candidate ``{"return": mean, "collisions": count, "seed": training seed}``.
    """
    return min(range(len(scores)), key=lambda i: (-scores[i]["return"], scores[i]["collisions"], scores[i]["seed"]))


def select(
    candidates: Sequence[Candidate],
    validation: int,
    test: int,
    validation_seed_of: int = 0,
    test_seed_of: int = 0,
    env_config: dict[str, Any] | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Validate every candidate, pick one (``choose``), report it and the expert on the test episodes.

    ``env_config`` overrides the candidates' own (which must agree: they are compared on one simulator).
    """
    from agrl_ros.checkpoint import load_checkpoint

    if not candidates:
        raise ValueError("no candidate: no run directory with run.json and last.pt")
    scenarios = sorted({c.scenario for c in candidates})
    if len(scenarios) > 1:
        raise ValueError(f"candidates of several scenarios ({', '.join(scenarios)}): select one scenario at a time")
    envs = {json.dumps(c.env_config, sort_keys=True) for c in candidates}
    if env_config is None and len(envs) > 1:
        raise ValueError(f"candidates trained on different scenario configs ({'; '.join(sorted(envs))}): give --env")
    env = dict(candidates[0].env_config if env_config is None else env_config)
    scenario = scenarios[0]
    validation_seeds = [SPLITS["validation"](validation_seed_of, e) for e in range(validation)]
    test_seeds = [SPLITS["test"](test_seed_of, e) for e in range(test)]  # the reset seeds run_episodes uses
    # seeds.py's ranges cannot overlap for these counts; a selection that saw a test episode would be worthless
    if set(validation_seeds) & set(test_seeds):
        raise ValueError("validation and test episodes overlap: choose fewer episodes")
    rows = []
    for c in candidates:
        progress(f"validating {c.method} seed {c.seed} ({c.checkpoint})")
        model = load_checkpoint(c.checkpoint).model
        metrics = summarise(run_episodes(model, scenario, validation, validation_seed_of, env, split="validation"))
        rows.append(
            {
                "checkpoint": str(c.checkpoint),
                "method": c.method,
                "seed": c.seed,
                "validation": metrics,
                "return": metrics["return"]["mean"],
                "collisions": round(metrics["collision"]["mean"] * validation),
            }
        )
    best = choose(rows)
    picked = candidates[best]
    progress(f"testing {picked.method} seed {picked.seed} and the expert on {test} test episodes")
    picked_rows = run_episodes(
        load_checkpoint(picked.checkpoint).model, scenario, test, test_seed_of, env, split="test"
    )
    expert_rows = run_episodes("expert", scenario, test, test_seed_of, env, split="test")
    return {
        "scenario": scenario,
        "env_config": env,
        "rule": "highest validation mean return; ties: fewer validation collisions, then the lower training seed",
        "validation": {"episodes": validation, "seed": validation_seed_of, "reset_seeds": validation_seeds},
        "test": {"episodes": test, "seed": test_seed_of, "reset_seeds": test_seeds},
        "candidates": [{k: v for k, v in r.items() if k not in ("return", "collisions")} for r in rows],
        "picked": {"checkpoint": str(picked.checkpoint), "method": picked.method, "seed": picked.seed},
        "picked_test": summarise(picked_rows),
        "expert_test": summarise(expert_rows),
        "per_episode": {"picked": picked_rows, "expert": expert_rows},
    }


def markdown(result: dict[str, Any]) -> str:
    """The selection as a markdown section: every candidate's validation figures, then the picked one's test."""
    v, t = result["validation"], result["test"]
    lines = [
        f"{result['scenario']}, scenario config {json.dumps(result['env_config'])}: {len(result['candidates'])} "
        f"candidates on {v['episodes']} validation episodes (reset seeds {v['reset_seeds'][0]}…"
        f"{v['reset_seeds'][-1]}), {result['rule']}; the pick and the expert on {t['episodes']} test episodes "
        f"(reset seeds {t['reset_seeds'][0]}…{t['reset_seeds'][-1]}).",
        "",
        "| candidate | validation return | validation collisions | |",
        "| --- | --- | --- | --- |",
    ]
    for c in result["candidates"]:
        m = c["validation"]
        mark = "**picked**" if c["checkpoint"] == result["picked"]["checkpoint"] else ""
        lines.append(
            f"| {c['method']} seed {c['seed']} | {m['return']['mean']:.2f} ± {m['return']['std']:.2f} | "
            f"{100 * m['collision']['mean']:.0f} % | {mark} |"
        )
    lines += [
        "",
        "| test episodes | return | success | collisions | avg. speed | safety cost | comfort cost | merge cost |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    picked = result["picked"]
    for name, m in (
        (f"{picked['method']} seed {picked['seed']}", result["picked_test"]),
        ("expert", result["expert_test"]),
    ):
        lines.append(
            f"| {name} | {m['return']['mean']:.2f} ± {m['return']['std']:.2f} | {100 * m['success']['mean']:.0f} % | "
            f"{100 * m['collision']['mean']:.0f} % | {m['avg_speed']['mean']:.2f} | {m['safety_cost']['mean']:.3f} | "
            f"{m['comfort_cost']['mean']:.3f} | {m['merge_cost']['mean']:.3f} |"
        )
    return "\n".join(lines) + "\n"
