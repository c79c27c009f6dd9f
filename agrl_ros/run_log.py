"""What a training run writes as it goes: ``episodes.csv``, ``exploration.npz``, TensorBoard scalars, a bar.

One row per episode (``CSV_COLUMNS``). The CSV is rewritten atomically when a run (re)starts and appended one
row per episode after that, so a killed run leaves every finished episode's row. TensorBoard scalars are logged
against the run's decision count (``total_steps``), as Stable-Baselines3 and CleanRL log against steps; the run's
settings go in as hyperparameters when the log closes, with the final figures as their metrics.

``exploration.npz`` holds one row per exploratory decision (written with each checkpoint): the decision's
index ``step``, its ``episode``, the ``action`` taken, the ``greedy`` action (argmax Q), D_a for every action
(``attribution_change``, NaN where the method's exploration computes none) and whether the episode ended in a
collision on that decision (``collided``). It is what shows whether argmax_a D_a settles on one action per seed
(``agrl explore-stats``). Each CSV row counts its episode's exploratory picks that equal the greedy action
(``explored_greedy``) and says whether a collision followed an exploratory decision (``collision_explored``).
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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
    "explored_greedy",
    "collision_explored",
)
# TensorBoard's episode/* scalars: the episode's metrics, ε and its exploratory count (not the bookkeeping)
BOOKKEEPING = {"episode", "wall_s", "total_steps", "updates", "loss", "lane_changes"}
SCALARS = tuple(k for k in CSV_COLUMNS[: CSV_COLUMNS.index("explored") + 1] if k not in BOOKKEEPING)


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


EXPLORATION = "exploration.npz"


@dataclass
class ExplorationLog:
    """The exploratory decisions of a run (see the module docstring); rows of episodes before ``kept`` survive
    a resume, the rest are played again."""

    path: Path
    kept_episodes: int = 0
    rows: list[tuple] = field(default_factory=list)  # (step, episode, action, greedy, collided, change [A])
    last_explored: bool = False
    episode_greedy: int = 0

    def __post_init__(self) -> None:
        if self.path.exists() and self.kept_episodes:
            with np.load(self.path, allow_pickle=False) as data:
                keep = data["episode"] < self.kept_episodes
                columns = [data[k][keep] for k in ("step", "episode", "action", "greedy", "collided")]
                changes = data["attribution_change"][keep]
            self.rows = [(*(int(c[i]) for c in columns), changes[i]) for i in range(len(changes))]

    def decision(self, step: int, episode: int, decision: Any) -> None:
        self.last_explored = bool(decision.explored)
        if not decision.explored:
            return
        greedy = int(np.argmax(decision.q))
        change = decision.attribution_change
        change = np.full(len(decision.q), np.nan, np.float32) if change is None else np.asarray(change, np.float32)
        self.rows.append((step, episode, int(decision.action), greedy, 0, change))
        self.episode_greedy += int(decision.action == greedy)

    def end_episode(self, collision: bool) -> dict[str, int]:
        """The episode's CSV fields; a collision on an exploratory last decision marks that row ``collided``."""
        collision_explored = bool(collision and self.last_explored)
        if collision_explored:
            self.rows[-1] = (*self.rows[-1][:4], 1, self.rows[-1][5])
        fields = {"explored_greedy": self.episode_greedy, "collision_explored": int(collision_explored)}
        self.episode_greedy, self.last_explored = 0, False
        return fields

    def save(self) -> None:
        n_actions = len(self.rows[0][5]) if self.rows else 0
        arrays = {
            name: np.array([r[i] for r in self.rows], dtype=dtype)
            for i, (name, dtype) in enumerate(
                [
                    ("step", np.int64),
                    ("episode", np.int32),
                    ("action", np.int16),
                    ("greedy", np.int16),
                    ("collided", np.bool_),
                ]
            )
        }
        arrays["attribution_change"] = (
            np.stack([r[5] for r in self.rows]) if self.rows else np.zeros((0, n_actions), np.float32)
        )
        atomic_write(self.path, lambda f: np.savez(f, **arrays))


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
        self.exploration = ExplorationLog(out / EXPLORATION, kept_episodes)
        self.rows: list[dict[str, Any]] = [r for r in read_rows(self.csv_path) if int(r["episode"]) < kept_episodes]
        if kept_episodes and "code" in meta:  # a resumed run lists every code version it ran under, oldest first
            meta["code"] = [*_started_under(out / "run.json"), *meta["code"]]
            meta["code"] = list(dict.fromkeys(meta["code"]))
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

    def decision(self, step: int, episode: int, decision: Any) -> None:
        """Note one decision (an ``exploration.Decision``) of ``episode``; ``step`` is the run's decision index."""
        self.exploration.decision(step, episode, decision)

    def checkpoint(self) -> None:
        """Write what is kept only at checkpoints (the exploration rows), beside the agent's own files."""
        self.exploration.save()

    def episode(self, row: dict[str, Any], loss: float | None) -> None:
        """Log one finished episode's row (CSV_COLUMNS keys but the exploration counts, which this adds)."""
        row.update(self.exploration.end_episode(bool(int(row["collision"]))))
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
            self.bar.total = self.bar.n  # a run that spent its decision budget ends before its episode count
            self.bar.close()


def _started_under(path: Path) -> list[str]:
    """The code versions an earlier start of this run recorded in its run.json (none for a run from before them)."""
    try:
        return list(json.loads(path.read_text()).get("code", []))
    except (OSError, ValueError, AttributeError):
        return []
