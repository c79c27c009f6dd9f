"""What every command shares: ``KEY=VALUE`` parsing, checks of names and values, and the usage-error type.

A ``UsageError`` (or another error the CLI boundary knows, see ``agrl_ros.cli``) becomes one line on stderr
and exit code 2. Checks run before any work starts, against the real config keys and field types, so a typo
is refused up front instead of being ignored or crashing an hour in.
"""

from __future__ import annotations

import argparse
import json
import sys
import types
import typing
from dataclasses import fields
from typing import Any


class UsageError(Exception):
    """A command-line mistake: the message names the bad value and what is allowed."""


ENV_HELP = "scenario config overrides (sim_bridge.config keys, docs/scenarios.md), e.g. duration=20"
SET_HELP = "training setting overrides (hyperparams.TrainConfig fields), e.g. lr=1e-3 batch_size=64"


class _Deprecated(argparse.Action):
    """An old spelling of ``--env`` / ``--set``: still taken for one release, with one line saying the new one."""

    def __init__(self, option_strings: list[str], dest: str, new: str = "", **kwargs: Any) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option=None):
        print(f"{parser.prog}: {option} is deprecated, use {self.new} (the old spelling goes in 0.2)", file=sys.stderr)
        setattr(namespace, self.dest, [*getattr(namespace, self.dest), *values])


def add_env_argument(parser: argparse.ArgumentParser, default: list[str] | None = None, old: str = "") -> None:
    """``--env KEY=VALUE ...``: the scenario config, the same option in every command (repeatable)."""
    parser.add_argument("--env", nargs="*", action="extend", default=default or [], metavar="KEY=VALUE", help=ENV_HELP)
    if old:
        parser.add_argument(old, nargs="*", dest="env", action=_Deprecated, new="--env", help=argparse.SUPPRESS)


def add_set_argument(parser: argparse.ArgumentParser, old: str = "") -> None:
    """``--set KEY=VALUE ...``: training settings, the same option in every command that trains (repeatable)."""
    parser.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE", help=SET_HELP)
    if old:
        parser.add_argument(old, nargs="*", dest="set", action=_Deprecated, new="--set", help=argparse.SUPPRESS)


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` pairs; VALUE is read as JSON when it parses (numbers, true, lists, objects), else as a string."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"expected KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def env_overrides(scenario: str, items: list[str]) -> dict[str, Any]:
    """``--env`` pairs checked against the scenario's config keys (sim_bridge.config.default_config)."""
    from sim_bridge.config import default_config

    pairs = parse_assignments(items)
    known = default_config(scenario)
    unknown = sorted(set(pairs) - set(known))
    if unknown:
        raise UsageError(f"--env {', '.join(unknown)}: not {scenario} config keys (docs/scenarios.md lists them)")
    for key, value in pairs.items():
        default = known[key]
        if isinstance(default, dict) and not isinstance(value, dict):
            raise UsageError(f"--env {key}={value!r}: expected a JSON object like {json.dumps(default)[:60]}")
        if isinstance(default, bool) != isinstance(value, bool) and default is not None:
            raise UsageError(f"--env {key}={value!r}: expected true or false")
        if isinstance(default, int | float) and not isinstance(default, bool) and not isinstance(value, int | float):
            raise UsageError(f"--env {key}={value!r}: expected a number")
    return pairs


def train_overrides(items: list[str]) -> dict[str, Any]:
    """``--set`` pairs checked against ``hyperparams.TrainConfig``'s fields and their types."""
    from agrl_ros.hyperparams import TrainConfig

    pairs = parse_assignments(items)
    hints = typing.get_type_hints(TrainConfig)
    types_by_name = {f.name: hints[f.name] for f in fields(TrainConfig)}
    for key, value in pairs.items():
        if key not in types_by_name:
            raise UsageError(f"--set {key}: not a training setting; known: {', '.join(sorted(types_by_name))}")
        want = types_by_name[key]
        ok = (
            isinstance(value, int) and not isinstance(value, bool)
            if want is int
            else isinstance(value, int | float) and not isinstance(value, bool)
            if want is float
            else True
        )
        if not ok:
            raise UsageError(f"--set {key}={value!r}: expected {'an integer' if want is int else 'a number'}")
        if isinstance(value, int | float) and value < 0:
            raise UsageError(f"--set {key}={value!r}: must not be negative")
        pairs[key] = float(value) if want is float else value
    return pairs


def at_least(minimum: int | float) -> typing.Callable[[str], int | float]:
    """argparse type: a number ≥ ``minimum`` (int if ``minimum`` is an int)."""
    kind: types.FunctionType | type = int if isinstance(minimum, int) else float

    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text} is below the minimum {minimum}")
        return value

    return parse


def positive_number(text: str) -> float:
    """argparse type: a number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text} must be greater than 0")
    return value


def ros_namespace(text: str) -> str:
    """argparse type: an absolute ROS namespace ("agrl" becomes "/agrl"), checked by rclpy's own rules."""
    from rclpy.validate_namespace import validate_namespace

    namespace = "/" + text.strip("/") if text.strip("/") else "/"
    try:
        validate_namespace(namespace)
    except Exception as err:  # noqa: BLE001 - InvalidNamespaceException: its first line says what is wrong
        reason = str(err).splitlines()[0].removeprefix("Invalid namespace: ").rstrip(":")
        raise argparse.ArgumentTypeError(f"{text!r}: {reason}") from None
    return namespace


SEED_HELP = "seed of the run: network initialisation, exploration and the training episodes' resets"


def describe_method(name: str) -> str:
    """One line on what a method is, read off its ``hyperparams.MethodSpec`` (so it cannot drift from it)."""
    from agrl_ros.hyperparams import METHODS

    spec = METHODS[name]
    if spec.backbone == "mlp":
        net = "MLP" + (", dueling" if spec.dueling else "") + (", double-DQN target" if spec.double else "")
    else:
        net = "KAN, dueling" + ((", gate from the prior" if spec.prior else ", gate at g = 1") if spec.gate else "")
    how = (", sampled" if spec.pick == "sample" else "") + (", shielded" if spec.shield else "")
    explore = "epsilon-greedy" if spec.metric == "random" else f"ASE ({spec.metric}{how})"
    bonus = f" + {spec.intrinsic.upper()} intrinsic reward" if spec.intrinsic else ""
    return f"{spec.label + ':':<16} {net}; {explore}{bonus}"


def methods_epilog() -> str:
    """The ``--method`` names, one line each (for a command's --help)."""
    from agrl_ros.hyperparams import METHODS

    lines = [f"  {name:<16} {describe_method(name)}" for name in METHODS]
    return "\n".join(
        [
            "methods (--method; gate = PAE-KAN prior-attention gate, ASE = attribution-sensitivity exploration):",
            *lines,
        ]
    )
