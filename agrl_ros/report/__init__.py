"""Tables and figures of paper §5 from run directories: ``runs`` (find, check, group), ``stats``, ``tables``, ``plots``.

- Table 4/6/7: training collisions and convergence episodes (eq. 33–34 with Table 3's W and R_th), mean ± std
  over seeds; a seed whose moving average never reaches R_th is counted apart ("reached k/n").
- Tables 8–10: greedy test metrics from each run's ``eval.json`` (``agrl eval --out``), mean ± std over seeds.
- Fig. 4-style learning curves (every metric of Tables 8-10), mean over seeds ± std.
- Fig. 9-style attribution heatmap: LRP-KAN relevance of one state, vehicles × features, one panel per action.

The names below are the report's API (``agrl report`` uses them); each has its home in one of the modules.
"""

from agrl_ros.report.plots import CURVES, plot_attribution_heatmap, plot_learning_curves
from agrl_ros.report.runs import (
    GroupKey,
    ReportError,
    Run,
    check_runs,
    coverage,
    find_runs,
    group,
    label,
    load_references,
    load_run,
    split_unfinished,
)
from agrl_ros.report.stats import (
    bootstrap_ci,
    convergence_episode,
    mean_std,
    minimum_detectable_effect,
    moving_average,
    permutation_p,
    stays_above_episode,
)
from agrl_ros.report.tables import TEST_COLUMNS, comparison_table, test_table, training_table

__all__ = [
    "CURVES",
    "TEST_COLUMNS",
    "GroupKey",
    "ReportError",
    "Run",
    "bootstrap_ci",
    "check_runs",
    "coverage",
    "comparison_table",
    "convergence_episode",
    "find_runs",
    "group",
    "label",
    "load_references",
    "load_run",
    "mean_std",
    "minimum_detectable_effect",
    "moving_average",
    "permutation_p",
    "plot_attribution_heatmap",
    "plot_learning_curves",
    "split_unfinished",
    "stays_above_episode",
    "test_table",
    "training_table",
]
