"""Experience replay in preallocated arrays (capacity 1e6, paper Table 2).

Every field is one NumPy array allocated once; a transition is written in place at ``pos`` and the
cursor wraps around, overwriting the oldest. ``np.zeros`` reserves address space but the OS maps pages
only when written, so a 1e6 buffer costs memory only for what a run actually stores.

Terminated and truncated are stored apart: a terminal state (crash, success, failure) has no future, so
the TD target does not bootstrap from it; a truncated one (time limit) does, from its real next state.
Saved with ``np.savez`` and loaded with ``allow_pickle=False``: plain arrays only.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agrl_ros.files import atomic_write, rng_from_text, rng_to_text


@dataclass
class Batch:
    obs: torch.Tensor  # [B, F] float32
    action: torch.Tensor  # [B] int64
    reward: torch.Tensor  # [B] float32
    next_obs: torch.Tensor  # [B, F] float32
    terminated: torch.Tensor  # [B] float32 (1 = no bootstrap)
    index: np.ndarray  # [B] buffer slots


class ReplayBuffer:
    FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated")

    def __init__(self, capacity: int, n_features: int, seed: int = 0) -> None:
        if capacity < 1:
            raise ValueError("replay capacity must be at least 1")
        self.capacity, self.n_features = int(capacity), int(n_features)
        self.obs = np.zeros((self.capacity, n_features), dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, n_features), dtype=np.float32)
        self.action = np.zeros(self.capacity, dtype=np.int64)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.bool_)
        self.truncated = np.zeros(self.capacity, dtype=np.bool_)
        self.pos, self.size = 0, 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    def add(
        self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool, truncated: bool
    ) -> int:
        """Store one transition; returns the slot it went to."""
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return i

    def sample(self, batch_size: int) -> Batch:
        """Uniform sample with replacement of stored transitions, as tensors sharing no memory with the buffer."""
        return self.gather(self.draw(batch_size))

    def draw(self, batch_size: int, size: int | None = None) -> np.ndarray:
        """The slots ``sample`` takes: uniform over the first ``size`` (default: the stored) transitions.

        ``sample`` is ``gather(draw(...))``; drawing apart lets a caller learn which slots the next update
        reads before the newest transition is stored (``overlap.plan_learn``): the same draw from the same RNG.
        """
        size = self.size if size is None else size
        if size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.rng.integers(0, size, size=batch_size)

    def gather(self, idx: np.ndarray) -> Batch:
        return Batch(
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.action[idx]),
            torch.from_numpy(self.reward[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.terminated[idx].astype(np.float32)),
            idx,
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the filled part (in slot order) with the cursor and sampler state, atomically."""
        path = Path(path)
        n = self.size
        arrays = {name: getattr(self, name)[:n] for name in self.FIELDS}
        meta = np.array([self.capacity, self.n_features, self.pos, self.size], dtype=np.int64)
        rng_state = np.frombuffer(rng_to_text(self.rng).encode(), dtype=np.uint8)
        atomic_write(path, lambda f: np.savez(f, meta=meta, rng_state=rng_state, **arrays))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, capacity: int | None = None) -> ReplayBuffer:
        """Read a buffer written by ``save`` (``capacity`` must be the saved one if given)."""
        with np.load(Path(path), allow_pickle=False) as data:
            saved_capacity, n_features, pos, size = (int(v) for v in data["meta"])
            if capacity is not None and capacity != saved_capacity:
                raise ValueError(f"{path}: replay capacity {saved_capacity}, expected {capacity}")
            buffer = cls(saved_capacity, n_features)
            for name in cls.FIELDS:
                getattr(buffer, name)[:size] = data[name]
            buffer.pos, buffer.size = pos, size
            try:
                rng_from_text(buffer.rng, bytes(data["rng_state"]).decode())
            except (ValueError, SyntaxError) as exc:
                raise ValueError(f"{path}: bad replay sampler state") from exc
        return buffer
