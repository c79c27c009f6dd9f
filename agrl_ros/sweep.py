"""An experiment grid: scenarios × methods × seeds, trained, evaluated and reported by one resumable command.

A grid file (TOML) names what to run; ``plan`` turns it into runs, ``run_grid`` runs every run that is not yet
finished on a backend (local processes or Ray tasks, both as ``concurrent.futures`` futures) and writes the
report. The two stages of the paper's AGRL pipeline are dependencies between runs: the prior (eq. 14–17) of a
scenario is computed from one finished run of ``[prior].method``/``seed``, and the runs of methods that need a
prior start once it exists.

A run directory ``OUT/<scenario>/<method>-s<seed>`` holds what ``agrl train`` writes plus ``eval.json`` (the
held-out test episodes, or the validation episodes of a grid with ``eval_split = "validation"``, which chooses a
setting that a test grid then reports) and ``done.json`` (written last: the run is finished). A run with a
complete checkpoint (policy, learner state and replay buffer) is resumed exactly; one without (e.g. a fresh
clone, where replay buffers are not committed) is started again from scratch, unless its training had finished
(its checkpoint holds its last episode): then only its evaluation is run. Re-running a finished grid does nothing.

``batch_seeds = N`` (N > 1) packs the runs that share scenario, method and settings into jobs of up to N seeds,
each trained by the seed-batched learner (``agrl_ros.batched``; ``update`` picks its update path); every run keeps
its own directory, resume point and evaluation. With ``batch_seeds = 1`` (the default) each run is a job of its
own on the one-seed loop (``training.train``). The setting is the grid's, so one grid never mixes the two loops.

``[variants.<name>]`` names a method with settings of its own, so that one grid can compare them: ``method`` (a
``hyperparams.METHODS`` name), ``train`` (``TrainConfig`` fields over the grid's ``[train]``) and ``prior`` (keys
of ``[prior]`` over the grid's, e.g. ``seeds`` and ``states``). A variant is listed in ``methods`` by its name; its
runs are ``OUT/<scenario>/<name>-s<seed>`` and their ``run.json`` says ``"method": "<name>"`` with
``"variant_of"`` the method trained, so the report keeps them apart from the method's own runs. A prior other
than the grid's is ``OUT/<scenario>/prior-<method>-s<seeds>-m<states>.pt``; one from several source runs
(``seeds = [0, 1, 2]``) splits its M states among them (``commands.prior.make_prior``).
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
from agrl_ros.seeds import SPLITS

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
    variant: str = ""  # the grid's [variants] name for this run of ``method`` with its own settings, if any
    eval_split: str = "test"  # seeds.SPLITS: "validation" for a grid that chooses a setting

    @property
    def reported(self) -> str:
        """The name the run goes by: its directory's, run.json's ``method``, the report's."""
        return self.variant or self.method

    @property
    def name(self) -> str:
        return f"{self.scenario}/{self.reported}-s{self.seed}"


@dataclass
class Grid:
    path: Path
    out: Path
    runs: list[RunSpec]
    # scenario -> (source runs, file, M, env): the grid's [prior] (OUT/<scenario>/prior.pt)
    priors: dict[str, tuple[tuple[Path, ...], Path, int, dict]] = field(default_factory=dict)
    # file -> (scenario, source runs, M): the priors of [variants] whose prior settings differ from the grid's
    variant_priors: dict[Path, tuple[str, tuple[Path, ...], int]] = field(default_factory=dict)
    report_out: Path | None = None
    reference: Path | None = None
    heatmap: Path | None = None  # checkpoint whose Fig. 9-style attribution heatmap the report draws
    # [report] with: grid files whose runs the report sets beside this grid's (e.g. the baselines beside AGRL);
    # they are reported and listed in coverage.md, never trained by this grid's sweep
    report_with: tuple[Path, ...] = ()
    batch_seeds: int = 1  # > 1: runs of one (scenario, method, settings) trained together, up to this many
    update: str = "auto"  # the batched learner's update path (agrl_ros.batched.UPDATE_PATHS)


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
        "eval_split",
        "checkpoint_every",
        "budget",
        "prior",
        "env",
        "train",
        "report",
        "batch_seeds",
        "update",
        "variants",
    }
    unknown = set(raw) - known
    if unknown:
        raise GridError(f"{path}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    base = path.parent
    out = (base / str(raw.get("out", "runs/grid"))).resolve()
    scenarios, methods, seeds = raw.get("scenarios", []), raw.get("methods", []), raw.get("seeds", [])
    variant_names = set(_table(raw, "variants", path))
    for name, values, allowed in (
        ("scenarios", scenarios, SCENARIOS),
        ("methods", methods, {*METHODS, *variant_names}),
    ):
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
    grid_prior = _prior_settings(_table(raw, "prior", path), f"{path}: [prior]")
    variants = _variants(_table(raw, "variants", path), methods, train, grid_prior, path)
    eval_episodes, checkpoint_every = int(raw.get("eval_episodes", 20)), int(raw.get("checkpoint_every", 10))
    if eval_episodes < 1 or checkpoint_every < 1:
        raise GridError(f"{path}: eval_episodes and checkpoint_every must be at least 1")
    eval_split = raw.get("eval_split", "test")
    if eval_split not in SPLITS:
        raise GridError(f"{path}: eval_split must be one of {list(SPLITS)}, got {eval_split!r}")
    report = _table(raw, "report", path)
    unknown = sorted(set(report) - {"out", "reference", "heatmap", "with"})
    if unknown:
        raise GridError(f"{path}: [report] {', '.join(unknown)}: not report settings (out, reference, heatmap, with)")
    paths = {key: (base / report[key]).resolve() if key in report else None for key in ("out", "reference", "heatmap")}
    beside = report.get("with", [])
    if not isinstance(beside, list) or not all(isinstance(g, str) and (base / g).is_file() for g in beside):
        raise GridError(f"{path}: [report] with must list grid files (relative to this one); got {beside!r}")
    batch_seeds, update = raw.get("batch_seeds", 1), raw.get("update", "auto")
    from agrl_ros.batched import UPDATE_PATHS

    if not isinstance(batch_seeds, int) or batch_seeds < 1 or update not in UPDATE_PATHS:
        raise GridError(f"{path}: batch_seeds must be an integer >= 1 and update one of {list(UPDATE_PATHS)}")
    grid = Grid(path, out, [], report_out=paths["out"], reference=paths["reference"], heatmap=paths["heatmap"])
    grid.report_with = tuple((base / g).resolve() for g in beside)
    grid.batch_seeds, grid.update = batch_seeds, update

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
        scenario_env = env_for(scenario)
        folder = out / scenario
        prior_files: dict[str, Path] = {}  # method or variant name -> the prior file its runs wait for
        sources: list[tuple[str, int]] = []  # the pretrained policies of stage 1: runs of their own
        for name in methods:
            base, _, settings = variants.get(name, (name, {}, grid_prior))
            if not method_spec(base).prior:
                continue
            prior_method, prior_seeds, states = settings
            runs_of_source = tuple(folder / f"{prior_method}-s{seed}" for seed in prior_seeds)
            if settings == grid_prior:
                prior_files[name] = folder / "prior.pt"
                grid.priors[scenario] = (runs_of_source, prior_files[name], states, scenario_env)
            else:
                tag = "-".join(str(seed) for seed in prior_seeds)
                prior_files[name] = folder / f"prior-{prior_method}-s{tag}-m{states}.pt"
                grid.variant_priors[prior_files[name]] = (scenario, runs_of_source, states)
            sources += [(prior_method, seed) for seed in prior_seeds if (prior_method, seed) not in sources]
        specs = [(m, s) for m in methods for s in seeds]
        specs = [source for source in sources if source not in specs] + specs
        for name, seed in specs:
            method, overrides = (variants[name][0], variants[name][1]) if name in variants else (name, {})
            grid.runs.append(
                RunSpec(
                    scenario,
                    method,
                    seed,
                    folder / f"{name}-s{seed}",
                    episodes,
                    max_steps,
                    scenario_env,
                    {**train, **overrides},
                    checkpoint_every,
                    eval_episodes,
                    int(raw.get("eval_seed", 0)),
                    prior_files.get(name),
                    name if name in variants else "",
                    eval_split,
                )
            )
    return grid


PriorSettings = tuple[str, tuple[int, ...], int]  # (method of the source runs, their seeds, M)


def _prior_settings(table: dict[str, Any], where: str, base: PriorSettings | None = None) -> PriorSettings:
    """``[prior]`` (or a variant's ``prior``) over ``base``: the source method, its seeds (``seed`` or
    ``seeds``), and M = ``states`` in all."""
    unknown = sorted(set(table) - {"method", "seed", "seeds", "states"})
    if unknown or ("seed" in table and "seeds" in table):
        raise GridError(f"{where}: {unknown or 'seed and seeds'}: prior settings are method, seed or seeds, states")
    method, seeds, states = base or ("kan-idrl", (0,), 400)
    method = str(table.get("method", method))
    if "seed" in table or "seeds" in table:
        seeds = tuple(table["seeds"]) if "seeds" in table else (table["seed"],)
    states = table.get("states", states)
    if method not in METHODS or method_spec(method).prior:
        raise GridError(f"{where}: method {method!r} must be a method that needs no prior")
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise GridError(f"{where}: seeds must be distinct non-negative integers")
    if not isinstance(states, int) or states < len(seeds):
        raise GridError(f"{where}: states must be an integer of at least 1 per source run")
    return method, tuple(seeds), states


def _variants(
    table: dict[str, Any], methods: list[str], train: dict[str, Any], grid_prior: PriorSettings, path: Path
) -> dict[str, tuple[str, dict[str, Any], PriorSettings]]:
    """``[variants.<name>]`` → name: (method, its [train] overrides, its prior settings), each checked."""
    out: dict[str, tuple[str, dict[str, Any], PriorSettings]] = {}
    for name, spec in table.items():
        where = f"{path}: [variants.{name}]"
        if not isinstance(spec, dict) or name in METHODS or name == "prior" or not name.replace("-", "").isalnum():
            raise GridError(f"{where}: a variant is a table named apart from every method (letters, digits, -)")
        unknown = sorted(set(spec) - {"method", "train", "prior"})
        if unknown or spec.get("method") not in METHODS:
            raise GridError(f"{where}: needs method = one of {sorted(METHODS)}, and may set train and prior only")
        if name not in methods:
            raise GridError(f"{where}: not in methods (list it there to run it)")
        overrides, prior = _table(spec, "train", path), _table(spec, "prior", path)
        try:
            scenario_config(next(iter(SCENARIOS)), **{**train, **overrides})
        except (TypeError, ValueError) as err:
            raise GridError(f"{where} train: {err}") from None
        if prior and not method_spec(spec["method"]).prior:
            raise GridError(f"{where}: {spec['method']} uses no prior")
        out[name] = (spec["method"], dict(overrides), _prior_settings(prior, f"{where} prior", grid_prior))
    return out


def is_done(run: RunSpec) -> bool:
    return (run.out / DONE).exists()


def resumable(run: RunSpec) -> bool:
    """A checkpoint with its learner state and replay buffer: ``--resume`` continues the run exactly."""
    return all((run.out / name).exists() for name in ("last.pt", "last.state.pt", "last.replay.npz"))


def trained(run: RunSpec) -> dict[str, Any] | None:
    """The training summary of a run whose training finished but whose evaluation did not, else None.

    Finished: ``last.pt`` was written after the run's last episode (its episode count, or the one that spent
    ``max_steps``), so the policy to evaluate is final and the learner state and replay buffer are not needed.
    The summary is ``training.run_summary``'s, read back from the CSV (each row holds the counters after it)."""
    from agrl_ros.checkpoint import CheckpointError
    from agrl_ros.run_log import read_rows
    from agrl_ros.training import agent_extra

    last = run.out / "last.pt"
    if is_done(run) or not last.exists():
        return None
    rows = read_rows(run.out / "episodes.csv")
    try:
        saved_after = int(agent_extra(last).get("episodes_done", -1))
    except (CheckpointError, TypeError, ValueError):  # an unreadable checkpoint: the run starts again (_prepare)
        return None
    if not rows or saved_after != len(rows):
        return None
    steps = int(rows[-1]["total_steps"])
    if len(rows) < run.episodes and (run.max_steps is None or steps < run.max_steps):
        return None
    return {
        "out": str(run.out),
        "episodes": len(rows),
        "collisions": sum(int(r["collision"]) for r in rows),
        "checkpoint": str(last),
        "steps": steps,
        "updates": int(rows[-1]["updates"]),
    }


def _prepare(run: RunSpec) -> bool:
    """Whether ``run`` resumes; a partial run without its replay buffer cannot be continued exactly: removed."""
    resume = resumable(run)
    if not resume and run.out.exists():
        shutil.rmtree(run.out)
    run.out.mkdir(parents=True, exist_ok=True)
    return resume


def _finish(run: RunSpec, summary: dict[str, Any], resume: bool, start: float) -> dict[str, Any]:
    """Evaluate ``run``'s policy on its split's episodes, then write ``eval.json`` and (last) ``done.json``."""
    from agrl_ros.evaluation import evaluate_checkpoint

    result = evaluate_checkpoint(run.out / "last.pt", run.eval_episodes, run.eval_seed, run.env, split=run.eval_split)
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


def train_and_evaluate(run: RunSpec) -> dict[str, Any]:
    """One grid run in a worker: train (resuming exactly where possible), evaluate on held-out seeds, mark done."""
    import contextlib
    import io

    import torch

    from agrl_ros.training import train

    torch.set_num_threads(1)
    start = time.perf_counter()
    if (summary := trained(run)) is not None:
        return _finish(run, summary, True, start)
    # Local workers: the env also gets a child process of its own (overlap.loop_env), even with a run on every
    # core; each episode runs on whichever copy has been faster lately. Ray tasks hold one CPU each and keep the
    # env in-process (commands/sweep.py sets AGRL_ENV_PROCESS=0 for them); the caller's setting still decides.
    resume = _prepare(run)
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
            variant=run.variant or None,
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
    return _finish(run, summary, resume, start)


def train_and_evaluate_batch(runs: list[RunSpec], update: str = "auto") -> list[dict[str, Any]]:
    """Runs of one scenario, method and settings, trained together (``batched.train_seeds``), each evaluated."""
    import contextlib
    import io

    import torch

    torch.set_num_threads(1)
    start = time.perf_counter()
    summaries = {run.name: summary for run in runs if (summary := trained(run)) is not None}
    todo = [run for run in runs if run.name not in summaries]
    resumes = {**dict.fromkeys(summaries, True), **{run.name: _prepare(run) for run in todo}}
    if todo:
        first = todo[0]
        with (
            (first.out / "train.log").open("a") as log,
            contextlib.redirect_stderr(log),
            contextlib.redirect_stdout(io.StringIO()),
        ):
            fresh = _train_batch(todo, update)
        summaries.update(zip([run.name for run in todo], fresh, strict=True))
    return [_finish(run, summaries[run.name], resumes[run.name], start) for run in runs]


def _train_batch(runs: list[RunSpec], update: str) -> list[dict[str, Any]]:
    from agrl_ros.batched import train_seeds

    first = runs[0]
    return train_seeds(
        first.scenario,
        first.method,
        [run.seed for run in runs],
        [run.out for run in runs],
        variant=first.variant or None,
        episodes=first.episodes,
        prior=first.prior,
        resume=True,  # each seed resumes from its own checkpoint where _prepare kept one
        env_config=first.env,
        checkpoint_every=first.checkpoint_every,
        max_steps=first.max_steps,
        progress=False,
        tensorboard=False,
        update=update,
        **first.train,
    )


def batch_key(run: RunSpec) -> tuple:
    """Runs with equal keys may share a batched job: everything but the seed and its directory."""
    return (
        run.scenario,
        run.method,
        run.episodes,
        run.max_steps,
        json.dumps(run.env, sort_keys=True),
        json.dumps(run.train, sort_keys=True),
        run.checkpoint_every,
        run.prior,
        run.variant,
    )


def pack(runs: list[RunSpec], size: int) -> list[list[RunSpec]]:
    """``runs`` in grid order, as jobs of up to ``size`` runs with one batch key each."""
    groups: dict[tuple, list[list[RunSpec]]] = {}
    jobs: list[list[RunSpec]] = []
    for run in runs:
        chunks = groups.setdefault(batch_key(run), [])
        if not chunks or len(chunks[-1]) >= size:
            chunks.append([])
            jobs.append(chunks[-1])
        chunks[-1].append(run)
    return jobs


def _last_wall(csv_path: Path) -> float | None:
    import csv

    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["wall_s"]) if rows else None


def make_prior(sources: tuple[Path, ...], prior_file: Path, states: int, env: dict[str, Any], seed: int = 12345) -> str:
    """Stage 1 → 2: ``agrl prior`` (eq. 14–15, M greedy states) on the finished source runs' policies (one run:
    exactly ``agrl prior --checkpoint RUN/last.pt``)."""
    import torch

    from agrl_ros.commands.prior import make_prior as prior_of

    torch.set_num_threads(1)
    checkpoints = [source / "last.pt" for source in sources]
    prior_of(checkpoints[0] if len(checkpoints) == 1 else checkpoints, prior_file, states, seed, env)
    return str(prior_file)


def prior_jobs(grid: Grid) -> list[tuple[str, tuple[Path, ...], Path, int, dict[str, Any]]]:
    """Every prior the grid makes: (what to call it, source runs, file, M, env of the rollouts). A variant's prior
    rolls out on its source runs' env (the scenario's, with any ``--env`` of the sweep)."""
    jobs = [(scenario, *prior) for scenario, prior in grid.priors.items()]
    env_of = {run.out: run.env for run in grid.runs}
    for prior_file, (scenario, sources, states) in grid.variant_priors.items():
        jobs.append((f"{scenario}/{prior_file.name}", sources, prior_file, states, env_of[sources[0]]))
    return jobs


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
    launched: set[str] = set()  # the priors submitted

    def ready(run: RunSpec) -> bool:
        return run.prior is None or run.prior.exists()

    started: set[Future] = set()

    def launch() -> None:
        for label, sources, prior_file, states, env in prior_jobs(grid):
            if len(futures) >= slots:
                return
            if label in launched or prior_file.exists() or not all((source / DONE).exists() for source in sources):
                continue
            launched.add(label)
            futures[submit(make_prior, sources, prior_file, states, env)] = ("prior", label)
            on_event("prior", label)
        if grid.batch_seeds == 1:
            for run in [r for r in pending if ready(r)][: max(slots - len(futures), 0)]:
                pending.remove(run)
                futures[submit(train_and_evaluate, run)] = ("run", run)
            return
        for job in pack([r for r in pending if ready(r)], grid.batch_seeds)[: max(slots - len(futures), 0)]:
            for run in job:
                pending.remove(run)
            futures[submit(train_and_evaluate_batch, job, grid.update)] = ("batch", job)

    launch()
    while futures:
        done, _ = wait(list(futures), timeout=5.0, return_when=FIRST_COMPLETED)
        for future, (kind, what) in futures.items():
            if kind != "prior" and future not in started:  # at most ``slots`` in flight: each one is running
                started.add(future)
                for run in _runs_of(kind, what):
                    on_event("start", run)
        running = [
            r for f, (kind, what) in futures.items() if kind != "prior" and f in started for r in _runs_of(kind, what)
        ]
        on_event("tick", running)
        for future in done:
            kind, what = futures.pop(future)
            try:
                result = future.result()
            except Exception as err:  # a worker's failure is reported, never fatal to the grid
                if kind == "prior":
                    failed[f"{what}/prior"] = f"{type(err).__name__}: {err}"
                    on_event("failed", (f"{what}/prior", failed[f"{what}/prior"]))
                    continue
                log = _runs_of(kind, what)[0].out / "train.log"  # a batch logs into its first run's directory
                for run in _runs_of(kind, what):
                    failed[run.name] = f"{type(err).__name__}: {err} (log: {log})"
                    on_event("failed", (run.name, failed[run.name]))
                continue
            if kind != "prior":
                results = result if kind == "batch" else [result]
                for run, outcome in zip(_runs_of(kind, what), results, strict=True):
                    finished.append(run.name)
                    on_event("done", (run, outcome))
        launch()
    blocked = [r.name for r in pending]
    return {"finished": finished, "failed": failed, "blocked": blocked}


def _runs_of(kind: str, what: Any) -> list[RunSpec]:
    return list(what) if kind == "batch" else [what]
