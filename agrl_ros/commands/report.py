"""Tables (like paper Tables 4 and 8-10), learning curves (Fig. 4) and an attribution heatmap (Fig. 9) from runs.

``agrl report runs/cmp --out runs/report --heatmap agrl_ros/policies/lane_change_agrl.pt`` finds every run
directory below the given ones, writes ``training.md``, ``test.md``, ``comparison.md``,
``learning_curves_<scenario>.png`` and ``attribution_heatmap.png`` into OUT, and prints the markdown.

Runs are pooled over seeds per scenario and method, so the same (method, seed) twice or unequal budgets
(episodes, max_steps) within a scenario are refused; ``--label A B`` (one per directory) or ``--apart`` (each
directory its own label) keeps the runs of each directory apart instead. OUT inside a ``docs/`` folder (the
shipped tables and figures) needs ``--update-docs``.

A run that has not reached its budget (episodes, or its decision cap) is still under way: it is left out and
named, never pooled with the finished seeds of its method (``--unfinished`` shows such runs under a label of
their own). ``agrl report --grid grids/study_ablation.toml`` reports a grid file's runs into its ``[report]`` folder
with its references (and the runs of the grids its ``[report] with`` lists), and ``coverage.md`` says which of
the grid's (method, seed) runs are reported, unfinished or missing. Besides the tables and curves: §5.4's Fig. 7
and Fig. 8 where their methods have runs, and rliable's IQM and P(X > Y) (``aggregate.md``) where the references
include random and expert.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agrl_ros.commands._args import add_env_argument, at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dirs", nargs="*", help="run directories, or folders holding them")
    parser.add_argument("--grid", default=None, help="a grid file: its runs, its [report] out and reference")
    parser.add_argument(
        "--unfinished", action="store_true", help="also show runs that have not reached their budget (labelled apart)"
    )
    parser.add_argument("--out", default=None, help="folder to write the tables and figures to (default runs/report)")
    parser.add_argument(
        "--label", nargs="+", default=None, metavar="NAME", help="one label per directory: their runs are kept apart"
    )
    parser.add_argument("--apart", action="store_true", help="keep each directory's runs apart, labelled by its path")
    parser.add_argument(
        "--update-docs", action="store_true", help="allow OUT inside a docs/ folder (overwrites the shipped results)"
    )
    parser.add_argument("--window", type=at_least(1), default=None, help="override Table 3's W")
    parser.add_argument("--threshold", type=float, default=None, help="override Table 3's R_th")
    parser.add_argument("--smooth", type=at_least(1), default=10, help="moving-average window of the learning curves")
    parser.add_argument("--heatmap", default=None, help="KAN checkpoint for the attribution heatmap")
    parser.add_argument("--state-seed", type=int, default=7, help="episode seed of the heatmap's state")
    parser.add_argument("--state-step", type=int, default=20, help="greedy decisions before the heatmap's state")
    add_env_argument(parser, ["road_engine=fast"])  # the heatmap state's episode
    parser.add_argument(
        "--reference",
        nargs="*",
        default=[],
        help="reference-policy eval files or folders (agrl headroom --out): rows and curve lines",
    )


def main(args: argparse.Namespace) -> int:
    import sys

    from agrl_ros import report
    from agrl_ros.checkpoint import load_checkpoint
    from agrl_ros.commands._args import UsageError, parse_assignments
    from agrl_ros.evaluation import state_after
    from agrl_ros.report.ablation import plot_ablation
    from agrl_ros.report.aggregate import write_aggregate

    if args.label and args.apart:
        raise UsageError("give --label or --apart, not both")
    expected: list[tuple[str, str, int]] = []
    dirs, out, reference, docs_asked = list(args.dirs), args.out, list(args.reference), args.update_docs
    if args.grid:
        from agrl_ros.sweep import load_grid

        grid = load_grid(args.grid)  # a GridError is one line at the CLI boundary
        if dirs or args.label or args.apart:
            raise UsageError("--grid reports the grid's own runs: give no directories, --label or --apart with it")
        # a [variants] run is reported under its own name (its run.json's method), not the method it trains;
        # [report] with: the runs of those grids are reported beside this one's (one level: theirs are not followed)
        specs = [r for g in [grid, *map(load_grid, grid.report_with)] for r in g.runs]
        expected = list(dict.fromkeys((r.scenario, r.variant or r.method, r.seed) for r in specs))
        dirs = list(dict.fromkeys(str(r.out) for r in specs if r.out.exists()))
        out = out or (str(grid.report_out) if grid.report_out else None)
        reference = reference or ([str(grid.reference)] if grid.reference else [])
        docs_asked = docs_asked or out == str(grid.report_out)  # the grid file names its report folder
        args.heatmap = args.heatmap or (str(grid.heatmap) if grid.heatmap else None)
    elif not dirs:
        raise UsageError("give run directories or --grid FILE")
    out = Path(out or "runs/report")
    docs = _docs_folder(out)
    if docs is not None and not docs_asked:
        raise UsageError(
            f"--out {out} is inside {docs} (shipped results): add --update-docs to overwrite them, or write to runs/"
        )
    heatmap = load_checkpoint(args.heatmap) if args.heatmap else None  # a bad file fails before any work
    labels = [str(d).rstrip("/") for d in dirs] if args.apart else args.label
    found = report.find_runs(dirs, labels)
    runs, unfinished = report.split_unfinished(found, require_done=bool(args.grid))
    if args.unfinished:
        for run in unfinished:  # shown, but never pooled with the finished seeds of the same method
            run.label = f"{run.label}, unfinished" if run.label else "unfinished"
        runs = found
    for run in unfinished:
        what = "shown apart" if args.unfinished else "left out"
        state = "not evaluated yet" if run.finished else f"{len(run.rows)}/{run.budget[0]} episodes"
        print(f"agrl report: {what}: {run.path} is unfinished ({state})", file=sys.stderr)
    if not runs:
        where = args.grid or " ".join(dirs)
        if not found:
            raise UsageError(f"no run with a finished episode (run.json + episodes.csv) under {where}")
        raise UsageError(f"no finished run under {where}: all {len(found)} are unfinished (--unfinished shows them)")
    report.check_runs(runs)  # a ReportError is one line at the CLI boundary
    out.mkdir(parents=True, exist_ok=True)
    scenarios = {r.scenario for r in runs}
    references = {s: by for s, by in report.load_references(reference).items() if s in scenarios}
    coverage = report.coverage([r for r in runs if not r.label.endswith("unfinished")], unfinished, expected)
    training = report.training_table(runs, args.window, args.threshold)
    test = report.test_table(runs, references)
    comparison = report.comparison_table(runs)
    (out / "coverage.md").write_text(coverage)
    (out / "training.md").write_text(training)
    (out / "test.md").write_text(test)
    (out / "comparison.md").write_text(comparison)
    written = report.plot_learning_curves(runs, out, args.smooth, references=references)
    written += report.plot_learning_curves(runs, out, args.smooth, by="decisions", references=references)
    finished = [r for r in runs if not r.label.endswith("unfinished")]
    written += plot_ablation(finished, out, args.smooth)
    aggregate = write_aggregate(finished, references, out, focus="agrl")
    if heatmap is not None:
        state = state_after(heatmap, args.state_seed, args.state_step, parse_assignments(args.env))
        written.append(report.plot_attribution_heatmap(heatmap, state, out / "attribution_heatmap.png"))
    print(coverage)
    print(training)
    print(test)
    print(comparison)
    if aggregate:
        print(aggregate)
    for path in written:
        print(f"wrote {path}")
    return 0


def _docs_folder(out: Path) -> Path | None:
    """The ``docs/`` folder that ``out`` is in (of this checkout or of the working directory), or None."""
    import agrl_ros

    resolved = out.resolve()
    for docs in (Path.cwd() / "docs", Path(agrl_ros.__file__).resolve().parents[1] / "docs"):
        if resolved.is_relative_to(docs.resolve()):
            return docs
    return None
