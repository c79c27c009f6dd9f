"""The episode seeds of every split, in one place, so that no test episode is ever a training episode.

Training run ``seed`` resets its episode ``e`` with ``episode_seed(seed, e)``; evaluation uses disjoint ranges:
``held_out_seed`` for the test episodes that report results, ``validation_seed`` for the episodes that choose
between policies or settings (so that a choice never sees the episodes it is then reported on).
"""

from __future__ import annotations

TRAIN_STRIDE = 1_000_003  # > any episode count: run seeds never share an episode
VALIDATION_SEED_BASE = 800_000_000
TEST_SEED_BASE = 900_000_000
EVAL_STRIDE = 10_007


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` of run ``seed``."""
    return seed * TRAIN_STRIDE + episode


def validation_seed(seed: int, episode: int) -> int:
    """Reset seed of validation episode ``episode`` of evaluation seed ``seed``: never a training or test seed."""
    return VALIDATION_SEED_BASE + seed * EVAL_STRIDE + episode


def held_out_seed(seed: int, episode: int) -> int:
    """Reset seed of test episode ``episode`` of evaluation seed ``seed``: never a training episode's seed."""
    return TEST_SEED_BASE + seed * EVAL_STRIDE + episode


SPLITS = {"test": held_out_seed, "validation": validation_seed}  # evaluation split name -> its reset seed
