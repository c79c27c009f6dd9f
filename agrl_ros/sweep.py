"""An experiment grid: scenarios × methods × seeds, trained, evaluated and reported by one resumable command.

A grid file (TOML) names what to run; ``plan`` turns it into runs, ``run_grid`` runs every run that is not yet
finished on a backend (local processes or Ray tasks, both as ``concurrent.futures`` futures) and writes the
report. The two stages of the paper's AGRL pipeline are dependencies between runs: the prior (eq. 14–17) of a
scenario is computed from one finished run of ``[prior].method``/``seed``, and the runs of methods that need a
prior start once it exists.

A run directory ``OUT/<scenario>/<method>-s<seed>`` holds what ``agrl train`` writes plus ``eval.json`` (the
held-out test episodes) and ``done.json`` (written last: the run is finished). A run with a complete checkpoint
(policy, learner state and replay buffer) is resumed exactly; one without (e.g. a fresh clone, where replay
buffers are not committed) is started again from scratch. Re-running a finished grid does nothing.
"""

from __future__ import annotations

import json
import shutil
import time
import tomllib
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agrl_ros.hyperparams import METHODS, SCENARIOS, method_spec, scenario_config

DONE = "done.json"


class GridError(ValueError):
    """A grid file that cannot be run; the message names the file and the problem."""


@dataclass(frozen=True)
class RunSpec:
    scenario: str
    method: str
    seed: int
    out: Path
    episodes: int
    max_steps: int | None
    env: dict[str, Any]
    train: dict[str, Any]
    checkpoint_every: int
    eval_episodes: int
    eval_seed: int
    prior: Path | None = None  # the prior file this run waits for (methods with a gated, prior-initialised net)

    @property
    def name(self) -> str:
        return f"{self.scenario}/{self.method}-s{self.seed}"


@dataclass
class Grid:
    path: Path
    out: Path
    runs: list[RunSpec]
    priors: dict[str, tuple[Path, Path, int, dict]] = field(default_factory=dict)  # scenario -> source, file, M, env
    report_out: Path | None = None
    reference: Path | None = None
    heatmap: Path | None = None  # checkpoint whose Fig. 9-style attribution heatmap the report draws


def _table(raw: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise GridError(f"{path}: [{key}] must be a table")
    return value


def load_grid(path: str | Path) -> Grid:
    """Parse and check a grid file; every name is checked against the real scenarios, methods and settings."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise GridError(f"{path}: {err}") from None
    known = {
        "out",
        "scenarios",
        "methods",
        "seeds",
        "eval_episodes",
        "eval_seed",
        "checkpoint_every",
        "budget",
        "prior",
        "env",
        "train",
        "report",
    }
    unknown = set(raw) - known
    if unknown:
        raise GridError(f"{path}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    base = path.parent
    out = (base / str(raw.get("out", "runs/grid"))).resolve()
    scenarios, methods, seeds = raw.get("scenarios", []), raw.get("methods", []), raw.get("seeds", [])
    for name, values, allowed in (("scenarios", scenarios, SCENARIOS), ("methods", methods, METHODS)):
        bad = [v for v in values if v not in allowed]
        if bad or not values:
            raise GridError(f"{path}: {name} {bad or values} not among {sorted(allowed)}")
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise GridError(f"{path}: seeds must be a non-empty list of non-negative integers")
    budget, env, train = _table(raw, "budget", path), _table(raw, "env", path), _table(raw, "train", path)
    try:
        scenario_config(scenarios[0], **train)  # unknown or ill-typed TrainConfig fields fail here
    except (TypeError, ValueError) as err:
        raise GridError(f"{path}: [train] {err}") from None
    prior = _table(raw, "prior", path)
    prior_method, prior_seed = str(prior.get("method", "kan-idrl")), int(prior.get("seed", 0))
    states = int(prior.get("states", 400))
    eval_episodes, checkpoint_every = int(raw.get("eval_episodes", 20)), int(raw.get("checkpoint_every", 10))
    if eval_episodes < 1 or checkpoint_every < 1 or states < 1:
        raise GridError(f"{path}: eval_episodes, checkpoint_every and [prior].states must be at least 1")
    report = _table(raw, "report", path)
    unknown = sorted(set(report) - {"out", "reference", "heatmap"})
    if unknown:
        raise GridError(f"{path}: [report] {', '.join(unknown)}: not report settings (out, reference, heatmap)")
    paths = {key: (base / report[key]).resolve() if key in report else None for key in ("out", "reference", "heatmap")}
    grid = Grid(path, out, [], report_out=paths["out"], reference=paths["reference"], heatmap=paths["heatmap"])

    def env_for(scenario: str) -> dict[str, Any]:
        """[env] keys for every scenario, then [env.<scenario>] on top."""
        return {**{k: v for k, v in env.items() if k not in SCENARIOS}, **env.get(scenario, {})}

    for scenario in scenarios:
        from sim_bridge.config import default_config

        unknown_env = set(env_for(scenario)) - set(default_config(scenario))
        if unknown_env:
            raise GridError(f"{path}: [env] keys {sorted(unknown_env)} are not {scenario} config keys")
        b = budget.get(scenario, {})
        episodes = int(b.get("episodes", scenario_config(scenario).episodes))
        max_steps = int(b["max_steps"]) if "max_steps" in b else None
        if episodes < 1 or (max_steps is not None and max_steps < 1):
            raise GridError(f"{path}: [budget.{scenario}] episodes and max_steps must be at least 1")
        needs_prior = [m for m in methods if method_spec(m).prior]
        prior_file = out / scenario / "prior.pt"
        if needs_prior:
            source = out / scenario / f"{prior_method}-s{prior_seed}"
            grid.priors[scenario] = (source, prior_file, states, env_for(scenario))
            if method_spec(prior_method).prior:
                raise GridError(f"{path}: [prior].method {prior_method!r} itself needs a prior")
        scenario_env = env_for(scenario)
        specs = [(m, s) for m in methods for s in seeds]
        if needs_prior and (prior_method, prior_seed) not in specs:
            specs.insert(0, (prior_method, prior_seed))  # the pretrained policy of stage 1 is a run of its own
        for method, seed in specs:
            grid.runs.append(
                RunSpec(
                    scenario,
                    method,
                    seed,
                    out / scenario / f"{method}-s{seed}",
                    episodes,
                    max_steps,
                    scenario_env,
                    dict(train),
                    checkpoint_every,
                    eval_episodes,
                    int(raw.get("eval_seed", 0)),
                    prior_file if method_spec(method).prior else None,
                )
            )
    return grid


def is_done(run: RunSpec) -> bool:
    return (run.out / DONE).exists()


def resumable(run: RunSpec) -> bool:
    """A checkpoint with its learner state and replay buffer: ``--resume`` continues the run exactly."""
    return all((run.out / name).exists() for name in ("last.pt", "last.state.pt", "last.replay.npz"))


def train_and_evaluate(run: RunSpec) -> dict[str, Any]:
    """One grid run in a worker: train (resuming exactly where possible), evaluate on held-out seeds, mark done."""
    import contextlib
    import io

    import torch

    from agrl_ros.evaluation import evaluate_checkpoint
    from agrl_ros.training import train

    torch.set_num_threads(1)
    # Local workers: the env also gets a child process of its own (training.loop_env), even with a run on every
    # core; each episode runs on whichever copy has been faster lately. One worker on two cores trains 1.5x
    # faster so, two on two cores are no slower (docs/training.md). Ray tasks hold one CPU each and keep the
    # env in-process (commands/sweep.py sets AGRL_ENV_PROCESS=0 for them); the caller's setting still decides.
    resume = resumable(run)
    if not resume and run.out.exists():
        shutil.rmtree(run.out)  # a partial run without its replay buffer cannot be continued exactly
    run.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with (
        (run.out / "train.log").open("a") as log,
        contextlib.redirect_stderr(log),
        contextlib.redirect_stdout(io.StringIO()),
    ):
        summary = train(
            run.scenario,
            run.method,
            run.seed,
            run.out,
            episodes=run.episodes,
            prior=run.prior,
            resume=resume,
            env_config=run.env,
            checkpoint_every=run.checkpoint_every,
            max_steps=run.max_steps,
            progress=False,
            tensorboard=False,
            **run.train,
        )
    result = evaluate_checkpoint(run.out / "last.pt", run.eval_episodes, run.eval_seed, run.env)
    (run.out / "eval.json").write_text(json.dumps(result, indent=1) + "\n")
    # training's own clock (episodes.csv wall_s) adds up every resumed segment; this call's clock includes eval
    train_wall = _last_wall(run.out / "episodes.csv")
    done = {
        **summary,
        "run": run.name,
        "train_wall_s": train_wall,
        "resumed": resume,
        "call_wall_s": round(time.perf_counter() - start, 1),
        "decisions_per_s": round(summary["steps"] / train_wall, 1) if train_wall else None,
    }
    (run.out / DONE).write_text(json.dumps(done, indent=1) + "\n")
    return done


def _last_wall(csv_path: Path) -> float | None:
    import csv

    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["wall_s"]) if rows else None


def make_prior(source: Path, prior_file: Path, states: int, env: dict[str, Any], seed: int = 12345) -> str:
    """Stage 1 → 2: ``agrl prior`` (eq. 14–15, M greedy states) on the finished source run's policy."""
    import torch

    from agrl_ros.commands.prior import make_prior as prior_of

    torch.set_num_threads(1)
    prior_of(source / "last.pt", prior_file, states, seed, env)
    return str(prior_file)


Submit = Callable[..., Future]


def run_grid(
    grid: Grid, submit: Submit, slots: int, on_event: Callable[[str, Any], None] = lambda *_: None
) -> dict[str, Any]:
    """Run every unfinished run of ``grid`` through ``submit(fn, *args) -> Future``; returns what happened.

    At most ``slots`` jobs are in flight, taken in grid order as they become ready (a prior as soon as its
    source run is done), so a scenario's AGRL runs start as soon as they can instead of queueing behind every
    other scenario. A failed run is reported with its log and does not stop the others; runs waiting for a
    prior whose source failed are reported as blocked.
    """
    pending = [r for r in grid.runs if not is_done(r)]
    finished = [r.name for r in grid.runs if is_done(r)]
    failed: dict[str, str] = {}
    futures: dict[Future, tuple[str, Any]] = {}
    prior_jobs: set[str] = set()

    def ready(run: RunSpec) -> bool:
        return run.prior is None or run.prior.exists()

    started: set[Future] = set()

    def launch() -> None:
        for scenario, (source, prior_file, states, env) in grid.priors.items():
            if len(futures) >= slots:
                return
            if scenario in prior_jobs or prior_file.exists() or not (source / DONE).exists():
                continue
            prior_jobs.add(scenario)
            futures[submit(make_prior, source, prior_file, states, env)] = ("prior", scenario)
            on_event("prior", scenario)
        for run in [r for r in pending if ready(r)][: max(slots - len(futures), 0)]:
            pending.remove(run)
            futures[submit(train_and_evaluate, run)] = ("run", run)

    launch()
    while futures:
        done, _ = wait(list(futures), timeout=5.0, return_when=FIRST_COMPLETED)
        for future, (kind, what) in futures.items():
            if kind == "run" and future not in started:  # at most ``slots`` in flight: each one is running
                started.add(future)
                on_event("start", what)
        on_event("tick", [what for f, (kind, what) in futures.items() if kind == "run" and f in started])
        for future in done:
            kind, what = futures.pop(future)
            try:
                result = future.result()
            except Exception as err:  # a worker's failure is reported, never fatal to the grid
                name = what.name if kind == "run" else f"{what}/prior"
                log = what.out / "train.log" if kind == "run" else None
                failed[name] = f"{type(err).__name__}: {err}" + (f" (log: {log})" if log else "")
                on_event("failed", (name, failed[name]))
                continue
            if kind == "run":
                finished.append(what.name)
                on_event("done", (what, result))
        launch()
    blocked = [r.name for r in pending]
    return {"finished": finished, "failed": failed, "blocked": blocked}
