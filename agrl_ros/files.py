"""Small persistence helpers shared by checkpoints, replay buffers, run logs and agents.

``atomic_write`` is the one way this project replaces a file: a reader (a decision node loading a policy, a
resumed run reading its CSV) sees the old file or the new one, never half of one, even if the writer is killed.
"""

from __future__ import annotations

import ast
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[IO[Any]], None], text: bool = False) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it, then rename it over ``path``.

    The file gets the permissions a plain ``open`` would give (mkstemp's are 0600): a policy or a CSV should be
    as readable as any file the user writes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w" if text else "wb", **({"newline": ""} if text else {})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def rng_to_text(rng: np.random.Generator) -> str:
    """A NumPy Generator's full state as text (``repr`` of its nested dict of str and int)."""
    return repr(rng.bit_generator.state)


def rng_from_text(rng: np.random.Generator, text: str) -> None:
    """Restore a state written by ``rng_to_text``; parsed as a literal, never evaluated."""
    state = ast.literal_eval(text)
    if not isinstance(state, dict):
        raise ValueError("not a random generator state")
    rng.bit_generator.state = state
