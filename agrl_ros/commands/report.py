"""Tables (like paper Tables 4 and 8-10), learning curves (Fig. 4) and an attribution heatmap (Fig. 9) from runs.

``agrl report runs/cmp --out runs/report --heatmap agrl_ros/policies/lane_change_agrl.pt`` finds every run
directory below the given ones, writes ``training.md``, ``test.md``, ``comparison.md``,
``learning_curves_<scenario>.png`` and ``attribution_heatmap.png`` into OUT, and prints the markdown.

Runs are pooled over seeds per scenario and method, so the same (method, seed) twice or unequal budgets
(episodes, max_steps) within a scenario are refused; ``--label A B`` (one per directory) or ``--apart`` (each
directory its own label) keeps the runs of each directory apart instead. OUT inside a ``docs/`` folder (the
shipped tables and figures) needs ``--update-docs``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agrl_ros.commands._args import add_env_argument, at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dirs", nargs="+", help="run directories, or folders holding them")
    parser.add_argument("--out", default="runs/report", help="folder to write the tables and figures to")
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
    from agrl_ros import report
    from agrl_ros.checkpoint import load_checkpoint
    from agrl_ros.commands._args import UsageError, parse_assignments
    from agrl_ros.evaluation import state_after

    if args.label and args.apart:
        raise UsageError("give --label or --apart, not both")
    out = Path(args.out)
    docs = _docs_folder(out)
    if docs is not None and not args.update_docs:
        raise UsageError(
            f"--out {out} is inside {docs} (shipped results): add --update-docs to overwrite them, or write to runs/"
        )
    heatmap = load_checkpoint(args.heatmap) if args.heatmap else None  # a bad file fails before any work
    labels = [str(d).rstrip("/") for d in args.dirs] if args.apart else args.label
    runs = report.find_runs(args.dirs, labels)
    if not runs:
        raise UsageError(f"no run with a finished episode (run.json + episodes.csv) under {' '.join(args.dirs)}")
    report.check_runs(runs)  # a ReportError is one line at the CLI boundary
    out.mkdir(parents=True, exist_ok=True)
    references = report.load_references(args.reference)
    training = report.training_table(runs, args.window, args.threshold)
    test = report.test_table(runs, references)
    comparison = report.comparison_table(runs)
    (out / "training.md").write_text(training)
    (out / "test.md").write_text(test)
    (out / "comparison.md").write_text(comparison)
    written = report.plot_learning_curves(runs, out, args.smooth, references=references)
    written += report.plot_learning_curves(runs, out, args.smooth, by="decisions", references=references)
    if heatmap is not None:
        state = state_after(heatmap, args.state_seed, args.state_step, parse_assignments(args.env))
        written.append(report.plot_attribution_heatmap(heatmap, state, out / "attribution_heatmap.png"))
    print(training)
    print(test)
    print(comparison)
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
