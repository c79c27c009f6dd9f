"""Safe policy checkpoints and global-attribution priors.

A checkpoint is a ``torch.save`` of plain data only (dicts, lists, str, numbers, tensors): the model's
``.config``, its ``state_dict``, the scenario, the feature and action names, the method and a format
version. It is read back with ``torch.load(weights_only=True)``, which refuses to unpickle any other
object, and then validated (format, version, keys, types, shapes, finiteness) before the network is
rebuilt with ``build_model(config)``. Files are written atomically: a temporary file in the same
directory, then ``os.replace``, so a crash mid-write never leaves a half-written policy under the name.

A prior (paper eq. 15) is the global feature importance u of a trained policy, stored the same way.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from agrl_ros.files import atomic_write
from agrl_ros.models import build_model

FORMAT_VERSION = 1
CHECKPOINT_FORMAT = "agrl_ros.checkpoint"
PRIOR_FORMAT = "agrl_ros.prior"
POLICY_DIR = Path(__file__).resolve().parent / "policies"


class CheckpointError(Exception):
    """A checkpoint or prior file that cannot be used; the message names the file and the problem."""


@dataclass
class Checkpoint:
    model: nn.Module
    config: dict[str, Any]
    scenario: str
    feature_names: tuple[str, ...]
    action_names: tuple[str, ...]
    method: str
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


@dataclass
class Prior:
    importance: torch.Tensor  # u, [F] (eq. 15), not yet min–max scaled
    feature_names: tuple[str, ...]
    scenario: str
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def _shipped(scenario: str, kind: str, what: str) -> Path:
    path = POLICY_DIR / f"{scenario.replace('-', '_')}_{kind}.pt"
    if not scenario.replace("-", "").isalnum() or not path.is_file():  # a name, never a path out of POLICY_DIR
        have = sorted({p.name.rsplit("_", 1)[0].replace("_", "-") for p in POLICY_DIR.glob(f"*_{kind}.pt")})
        raise CheckpointError(
            f"no shipped {what} for scenario {scenario!r} (shipped: {', '.join(have) or 'none'}); pass one explicitly"
        )
    return path


def shipped_policy_path(scenario: str = "lane-change") -> Path:
    """The PAE-KAN policy shipped for ``scenario`` (the decision node's default); CheckpointError if none is."""
    return _shipped(scenario, "agrl", "policy")


def shipped_prior_path(scenario: str = "lane-change") -> Path:
    """The global prior the shipped ``scenario`` policy's gate was initialised from; CheckpointError if none."""
    return _shipped(scenario, "prior", "prior")


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` through ``files.atomic_write``: a reader sees the old file or the new one, never half."""
    return atomic_write(path, lambda f: torch.save(obj, f))


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, hex: what a checkpoint announcement carries for the reader to verify."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def safe_torch_load(path: str | os.PathLike, what: str = "checkpoint", sha256: str | None = None) -> Any:
    """``torch.load(weights_only=True)`` with every failure turned into a ``CheckpointError``. With ``sha256``
    the bytes are read once, checked against it, and those same bytes are loaded (no swap in between)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such {what} file")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"{path}: cannot read the {what}: {err}") from None
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256.lower():
        raise CheckpointError(
            f"{path}: content hash mismatch (sha256 {hashlib.sha256(data).hexdigest()}, announced {sha256})"
        )
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - zip, pickle and EOF errors all mean the same thing here
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path}: not a readable {what} (truncated, corrupt, or holding objects other than plain "
            f"tensors and containers, which are never unpickled): {reason}"
        ) from None


def _names(value: Any, key: str, path: Path) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise CheckpointError(f"{path}: {key!r} must be a list of strings")
    return tuple(value)


def _check_header(data: Any, fmt: str, path: Path, required: Sequence[str]) -> None:
    if not isinstance(data, dict) or data.get("format") != fmt:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path}: not an {fmt} file (format field is {found!r})")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {version!r}, this code reads version {FORMAT_VERSION}")
    missing = [k for k in required if k not in data]
    if missing:
        raise CheckpointError(f"{path}: missing keys {missing}")


def save_checkpoint(
    path: str | os.PathLike,
    model: nn.Module,
    *,
    scenario: str,
    feature_names: Sequence[str],
    action_names: Sequence[str],
    method: str = "agrl",
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a policy checkpoint atomically; ``extra`` must hold plain data (str, numbers, lists, dicts)."""
    config = dict(model.config)
    if len(feature_names) != config["n_features"] or len(action_names) != config["n_actions"]:
        raise ValueError(
            f"{len(feature_names)} feature / {len(action_names)} action names for a model of "
            f"{config['n_features']} inputs / {config['n_actions']} actions"
        )
    data = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "scenario": scenario,
        "feature_names": list(feature_names),
        "action_names": list(action_names),
        "method": method,
        "extra": dict(extra or {}),
    }
    return atomic_torch_save(data, path)


def load_checkpoint(path: str | os.PathLike, sha256: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint (against ``sha256`` first, if given); the model comes back in eval mode.
    Raises ``CheckpointError``."""
    path = Path(path)
    data = safe_torch_load(path, "checkpoint", sha256)
    keys = ("config", "state_dict", "scenario", "feature_names", "action_names", "method")
    _check_header(data, CHECKPOINT_FORMAT, path, keys)
    config, state = data["config"], data["state_dict"]
    if not isinstance(config, dict) or not isinstance(state, dict):
        raise CheckpointError(f"{path}: 'config' and 'state_dict' must be dicts")
    try:
        model = build_model(config)
    except Exception as err:  # noqa: BLE001 - any bad config is the file's fault
        raise CheckpointError(f"{path}: cannot build a model from config {config!r}: {err}") from None
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: state_dict does not fit its config (missing {missing}, extra {unexpected})")
    for key, ref in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor) or value.shape != ref.shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise CheckpointError(f"{path}: {key} has shape {shape}, the config needs {tuple(ref.shape)}")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{path}: {key} holds NaN or infinite values")
    model.load_state_dict(state)
    model.eval()
    features = _names(data["feature_names"], "feature_names", path)
    actions = _names(data["action_names"], "action_names", path)
    if len(features) != config["n_features"] or len(actions) != config["n_actions"]:
        raise CheckpointError(
            f"{path}: {len(features)} feature / {len(actions)} action names for a model of "
            f"{config['n_features']} inputs / {config['n_actions']} actions"
        )
    if not isinstance(data["scenario"], str) or not isinstance(data["method"], str):
        raise CheckpointError(f"{path}: 'scenario' and 'method' must be strings")
    extra = data.get("extra", {})
    if not isinstance(extra, dict):
        raise CheckpointError(f"{path}: 'extra' must be a dict")
    return Checkpoint(model, config, data["scenario"], features, actions, data["method"], extra, path)


def save_prior(
    path: str | os.PathLike,
    importance: torch.Tensor,
    *,
    feature_names: Sequence[str],
    scenario: str,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a global prior u [F] (eq. 15) atomically."""
    importance = torch.as_tensor(importance, dtype=torch.float32).detach().cpu().reshape(-1)
    if importance.numel() != len(feature_names):
        raise ValueError(f"{importance.numel()} importances for {len(feature_names)} feature names")
    data = {
        "format": PRIOR_FORMAT,
        "format_version": FORMAT_VERSION,
        "importance": importance.clone(),
        "feature_names": list(feature_names),
        "scenario": scenario,
        "extra": dict(extra or {}),
    }
    return atomic_torch_save(data, path)


def load_prior(path: str | os.PathLike) -> Prior:
    """Read and validate a prior. Raises ``CheckpointError``."""
    path = Path(path)
    data = safe_torch_load(path, "prior")
    _check_header(data, PRIOR_FORMAT, path, ("importance", "feature_names", "scenario"))
    importance, features = data["importance"], _names(data["feature_names"], "feature_names", path)
    if not isinstance(importance, torch.Tensor) or importance.dim() != 1 or importance.numel() != len(features):
        raise CheckpointError(f"{path}: 'importance' must be a 1-D tensor with one value per feature name")
    if not torch.isfinite(importance).all() or (importance < 0).any():
        raise CheckpointError(f"{path}: importance must be finite and non-negative (it is a mean of |r|)")
    if math.isclose(float(importance.max() - importance.min()), 0.0):
        raise CheckpointError(f"{path}: importance is constant, so it carries no prior (eq. 16 would divide by 0)")
    return Prior(importance.float(), features, str(data["scenario"]), dict(data.get("extra", {})), path)
