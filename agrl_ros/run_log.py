"""What a training run writes as it goes: ``episodes.csv``, TensorBoard scalars and a progress bar.

One row per episode (``CSV_COLUMNS``). The CSV is rewritten atomically when a run (re)starts and appended one
row per episode after that, so a killed run leaves every finished episode's row. TensorBoard scalars are logged
against the run's decision count (``total_steps``), as Stable-Baselines3 and CleanRL log against steps; the run's
settings go in as hyperparameters when the log closes, with the final figures as their metrics.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Any

from agrl_ros.files import atomic_write

CSV_COLUMNS = (
    "episode",
    "return",
    "success",
    "collision",
    "avg_speed",
    "safety_cost",
    "comfort_cost",
    "merge_cost",
    "steps",
    "epsilon",
    "wall_s",
    "total_steps",
    "updates",
    "explored",
    "loss",
    "lane_changes",
)
SCALARS = (
    "return",
    "success",
    "collision",
    "avg_speed",
    "safety_cost",
    "comfort_cost",
    "merge_cost",
    "steps",
    "epsilon",
    "explored",
)


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


class RunLog:
    """The run directory's episode log. ``rows`` are the episodes kept from before (a resume) plus new ones."""

    def __init__(
        self,
        out: Path,
        meta: dict[str, Any],
        kept_episodes: int = 0,
        total: int | None = None,
        progress: bool = True,
        tensorboard: bool = True,
        desc: str = "",
    ) -> None:
        self.out, self.meta = out, meta
        self.csv_path = out / "episodes.csv"
        self.rows: list[dict[str, Any]] = [r for r in read_rows(self.csv_path) if int(r["episode"]) < kept_episodes]
        atomic_write(out / "run.json", lambda f: f.write(json.dumps(meta, indent=2) + "\n"), text=True)
        atomic_write(self.csv_path, self._write_all, text=True)
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            step = int(self.rows[-1]["total_steps"]) if self.rows else 0
            self.writer = SummaryWriter(str(out / "tb"), purge_step=step)
        self.bar = None
        if progress:
            from tqdm import tqdm

            if tensorboard and not kept_episodes:
                print(f"TensorBoard: tensorboard --logdir {out / 'tb'}", file=sys.stderr)
            self.bar = tqdm(total=total, initial=kept_episodes, desc=desc, unit="ep", dynamic_ncols=True)

    def _write_all(self, f: Any) -> None:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(self.rows)

    @property
    def collisions(self) -> int:
        return sum(int(r["collision"]) for r in self.rows)

    def episode(self, row: dict[str, Any], loss: float | None) -> None:
        """Log one finished episode's row (CSV_COLUMNS keys)."""
        self.rows.append(row)
        with self.csv_path.open("a", newline="") as f:
            csv.DictWriter(f, CSV_COLUMNS).writerow(row)
        if self.writer is not None:
            step = int(row["total_steps"])
            for key in SCALARS:
                self.writer.add_scalar(f"episode/{key}", float(row[key]), step)
            if loss is not None:
                self.writer.add_scalar("learner/td_loss", loss, step)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(ret=f"{row['return']:.1f}", eps=f"{row['epsilon']:.2f}", col=self.collisions)

    def close(self) -> None:
        if self.writer is not None:
            if self.rows:
                last = self.rows[-1]
                hparams = {k: v if isinstance(v, int | float | str) else json.dumps(v) for k, v in self.meta.items()}
                metrics = {"hparam/collisions": float(self.collisions), "hparam/last_return": float(last["return"])}
                self.writer.add_hparams(hparams, metrics, run_name=".", global_step=int(last["total_steps"]))
            self.writer.close()
        if self.bar is not None:
            self.bar.close()
