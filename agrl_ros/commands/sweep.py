"""Run an experiment grid (scenarios × methods × seeds): train, evaluate on held-out seeds, report; resumable.

Example: ``agrl sweep grids/paper.toml`` (local worker processes, one per core) or ``agrl sweep grids/paper.toml
--backend ray [--address auto]``. Every run not yet finished is run (interrupted ones resume exactly when their
replay buffer is there, else restart, except that one whose training finished is only evaluated); a finished grid
only rewrites its report. Ctrl-C stops cleanly: rerun the same command to go on.
``--only yielding/dqn merging/*`` runs part of a grid (one command per core or machine, each with its own part);
``--batch-seeds 5`` splits a grid's batches. The grid file format is in docs/training.md.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

from agrl_ros.commands._args import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agrl_ros.commands._args import add_env_argument, add_set_argument, at_least

    parser.add_argument("grid", help="grid file (TOML)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="where the runs run")
    parser.add_argument(
        "--workers",
        type=at_least(1),
        default=os.cpu_count() or 1,
        help="local: worker processes; ray without --address: CPUs of the local instance",
    )
    parser.add_argument("--address", default=None, help="ray: cluster to join ('auto' = the running one)")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their state, run nothing")
    parser.add_argument("--no-report", action="store_true", help="skip the report at the end")
    parser.add_argument(
        "--only",
        nargs="+",
        metavar="PATTERN",
        default=None,
        help="run only these runs: SCENARIO/METHOD or SCENARIO/METHOD-sSEED, shell patterns allowed (merging/*, "
        "'yielding/dqn-s[0-4]'); the runs whose prior they wait for come too",
    )
    parser.add_argument(
        "--batch-seeds",
        type=at_least(1),
        default=None,
        help="seeds per batch job instead of the grid's batch_seeds (a seed's run does not depend on its batch), "
        "e.g. 5 to train a 10-seed method on two cores",
    )
    add_env_argument(parser)  # on top of the grid's [env], for every run
    add_set_argument(parser)  # on top of the grid's [train], for every run


def _exit_with_parent(parent: int) -> None:
    """Worker initialiser: a worker whose driver is gone (killed, not Ctrl-C'd) stops instead of running on."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _local_backend(workers: int) -> tuple[Any, Any, int]:
    # spawn: each worker imports torch afresh (forking a process that already runs torch threads can deadlock)
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=get_context("spawn"), initializer=_exit_with_parent, initargs=(os.getpid(),)
    )
    return pool.submit, lambda: pool.shutdown(wait=False, cancel_futures=True), workers


def _ray_backend(workers: int, address: str | None) -> tuple[Any, Any, int]:
    try:
        import ray
    except ImportError:
        raise UsageError("--backend ray needs ray (pip install -r requirements-ray.txt)") from None
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    slots = max(int(ray.cluster_resources().get("CPU", workers)), 1)  # one run per CPU of the cluster
    remote = {}

    # A task holds one of the cluster's CPUs, so its env steps in-process (no second process per task, and no
    # fork inside a Ray worker), unless the caller's AGRL_ENV_PROCESS says otherwise.
    env_vars = {"AGRL_ENV_PROCESS": os.environ.get("AGRL_ENV_PROCESS", "0")}

    def submit(fn: Any, *args: Any) -> Future:
        task = remote.setdefault(fn, ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": env_vars})(fn))
        return task.remote(*args).future()

    return submit, ray.shutdown, slots


def with_overrides(grid: Any, env: list[str], settings: list[str]) -> Any:
    """The grid with ``--env`` / ``--set`` on top of its [env] / [train] for every run.

    A run already started (its run.json is there) keeps what it was started with: different settings for it are
    refused, since a resumed run must continue the run it was.
    """
    import json
    from dataclasses import replace

    from agrl_ros.commands._args import env_overrides, train_overrides

    if not env and not settings:
        return grid
    pairs = train_overrides(settings)
    runs = [replace(r, env={**r.env, **env_overrides(r.scenario, env)}, train={**r.train, **pairs}) for r in grid.runs]
    for run in runs:
        started = run.out / "run.json"
        if started.exists():
            meta = json.loads(started.read_text())
            if (meta.get("env_config"), meta.get("overrides")) != (run.env, run.train):
                raise UsageError(
                    f"{run.name} was started with --env {meta.get('env_config')} --set {meta.get('overrides')}: "
                    f"rerun it without these overrides, or give the grid another out"
                )
    grid.runs = runs
    grid.priors = {s: (*p[:3], {**p[3], **env_overrides(s, env)}) for s, p in grid.priors.items()}
    return grid


def only(grid: Any, patterns: list[str]) -> Any:
    """The grid restricted to the runs ``patterns`` name (``fnmatch`` on ``scenario/method`` and on the run's
    name), with the priors they wait for that are not yet made and the runs those are made from."""
    from fnmatch import fnmatchcase

    def named(run: Any) -> bool:
        return any(fnmatchcase(f"{run.scenario}/{run.reported}", p) or fnmatchcase(run.name, p) for p in patterns)

    chosen = [r for r in grid.runs if named(r)]
    if not chosen:
        example = f" (runs are named like {grid.runs[0].name})" if grid.runs else ""
        raise UsageError(f"--only {' '.join(patterns)}: no run of {grid.path} matches{example}")
    unmade = {r.prior for r in chosen if r.prior is not None and not r.prior.exists()}
    priors = {s: p for s, p in grid.priors.items() if p[1] in unmade}
    variant_priors = {f: p for f, p in grid.variant_priors.items() if f in unmade}
    sources = {out for p in priors.values() for out in p[0]} | {out for p in variant_priors.values() for out in p[1]}
    grid.runs = [r for r in grid.runs if r in chosen or r.out in sources]
    grid.priors, grid.variant_priors = priors, variant_priors
    return grid


def _episodes(run: Any) -> int:
    try:
        with (run.out / "episodes.csv").open() as f:
            return max(sum(1 for _ in f) - 1, 0)
    except OSError:
        return 0


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from agrl_ros.sweep import is_done, load_grid, pack, resumable, run_grid, trained

    grid = load_grid(args.grid)  # a GridError is one line at the CLI boundary
    report_grid, any_done = grid.path, any(is_done(r) for r in grid.runs)  # the report covers the whole grid
    if args.only:
        grid = only(grid, args.only)
    grid = with_overrides(grid, args.env, args.set)  # after --only: the runs it leaves out are not checked
    if args.batch_seeds is not None:
        grid.batch_seeds = args.batch_seeds
    todo = [r for r in grid.runs if not is_done(r)]
    if args.dry_run:
        for run in grid.runs:
            state = "done" if is_done(run) else "eval" if trained(run) else "resume" if resumable(run) else "new"
            print(f"{state:7s} {run.name}  episodes {run.episodes}  max_steps {run.max_steps}")
        if grid.batch_seeds > 1:  # which of the runs to do train together, one process each
            for job in pack(todo, grid.batch_seeds):
                print(f"batch   {' '.join(run.name for run in job)}")
        return 0
    failed: dict[str, str] = {}
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # `kill` stops the grid like Ctrl-C does
    if todo:
        submit, close, slots = (
            _ray_backend(args.workers, args.address) if args.backend == "ray" else _local_backend(args.workers)
        )
        bar = tqdm(total=len(grid.runs), initial=len(grid.runs) - len(todo), desc="grid", unit="run")

        def on_event(kind: str, what: Any) -> None:
            if kind == "start":
                tqdm.write(f"start   {what.name}  (log {what.out / 'train.log'})")
            elif kind == "prior":
                tqdm.write(f"prior   {what}")
            elif kind == "done":
                run, result = what
                bar.update(1)
                tqdm.write(
                    f"done    {run.name}: {result['episodes']} episodes, {result['steps']} decisions, "
                    f"{result['collisions']} collisions, {result['train_wall_s']} s training "
                    f"({result['decisions_per_s']} decisions/s)"
                )
            elif kind == "failed":
                tqdm.write(f"FAILED  {what[0]}: {what[1]}")
            elif kind == "tick":  # the episodes each running run has finished so far
                bar.set_postfix_str("  ".join(f"{run.name} ep {_episodes(run)}/{run.episodes}" for run in what))

        try:
            outcome = run_grid(grid, submit, slots, on_event)
        except KeyboardInterrupt:
            close()
            bar.close()
            print(
                "agrl sweep: interrupted; finished episodes are in each run's episodes.csv, and the same command "
                "resumes",
                file=sys.stderr,
                flush=True,
            )
            sys.stdout.flush()
            # Not a normal exit: that would join the workers, which run on until their runs end. Without the driver
            # they stop within a second (_exit_with_parent); each run resumes from its last checkpoint.
            os._exit(130)
        close()
        bar.close()
        failed = outcome["failed"]
        for name in outcome["blocked"]:
            print(f"blocked {name}: its prior's source run failed", file=sys.stderr)
    if grid.report_out and not args.no_report:
        from agrl_ros.commands import report

        if not (any_done or any(is_done(r) for r in grid.runs)):  # a run still under way is not a result
            print("agrl sweep: no finished run to report yet", file=sys.stderr)
            return 1 if failed else 0
        # --grid: the grid's finished runs, its [report] folder and reference, and coverage.md naming what is missing
        argv = ["--grid", str(report_grid)]
        parser = argparse.ArgumentParser(prog="agrl report")
        report.add_arguments(parser)
        report.main(parser.parse_args(argv))
    selected = " selected" if args.only else ""
    print(
        f"agrl sweep: {sum(is_done(r) for r in grid.runs)}/{len(grid.runs)}{selected} runs finished, "
        f"{len(failed)} failed"
    )
    return 1 if failed else 0
