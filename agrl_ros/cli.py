"""The `agrl` command line.

One general mechanism: ``agrl NAME ...`` runs ``agrl_ros.commands.NAME`` and ``agrl bench NAME ...`` runs
``agrl_ros.benchmarks.NAME``. Each such module has a docstring (its first line is the help text),
``add_arguments(parser)`` and ``main(args) -> int``. Modules are imported only when chosen (the name list reads
their docstrings from source), so the command starts fast and a broken optional module cannot break the others.

One error boundary: a usage error, a bad file (checkpoint, prior, grid) or a refused setting prints one line,
``agrl NAME: what is wrong``, on stderr and exits 2; ``AGRL_DEBUG=1`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import importlib
import importlib.util
import os
import pkgutil
import re
import sys
import typing
from pathlib import Path
from types import ModuleType

GROUPS = {"": "agrl_ros.commands", "bench": "agrl_ros.benchmarks"}


def _names(package: str) -> list[str]:
    module = importlib.import_module(package)
    return sorted(m.name for m in pkgutil.iter_modules(module.__path__) if not m.name.startswith("_"))


def _load(package: str, name: str) -> ModuleType:
    return importlib.import_module(f"{package}.{name.replace('-', '_')}")


def _summary(package: str, name: str) -> str:
    """The first line of a command module's docstring, read from its source (importing it could take seconds)."""
    spec = importlib.util.find_spec(f"{package}.{name}")
    try:
        doc = ast.get_docstring(ast.parse(Path(spec.origin).read_text())) if spec and spec.origin else None
    except (OSError, SyntaxError, ValueError):
        doc = None
    return (doc or "").strip().splitlines()[0] if doc and doc.strip() else ""


def _usage(group: str) -> str:
    package = GROUPS[group]
    prefix = f"agrl {group} " if group else "agrl "
    lines = [f"usage: {prefix}NAME [options]   ({prefix}NAME --help for its options)", "", "names:"]
    names = _names(package)
    if not group:
        names = ["bench", *names]
    width = max(len(n) for n in names)
    for name in names:
        if not group and name == "bench":
            lines.append(f"  {'bench':<{width}}  benchmarks: " + ", ".join(_names(GROUPS["bench"])))
            continue
        lines.append(f"  {name.replace('_', '-'):<{width}}  {_summary(package, name)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(list(sys.argv[1:] if argv is None else argv))
    except BrokenPipeError:  # `agrl ... | head` closed stdout: stop quietly (the Python docs' recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _main(argv: list[str]) -> int:
    group = ""
    if argv and argv[0] == "bench":
        group, argv = "bench", argv[1:]
    if not group and argv[:1] == ["--version"]:
        from agrl_ros import __version__

        print(f"agrl {__version__}")
        return 0
    if not argv or argv[0] in {"-h", "--help"}:
        print(_usage(group))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    package = GROUPS[group]
    names = [n.replace("_", "-") for n in _names(package)] + ([] if group else ["bench"])
    if name.replace("_", "-") not in names:
        close = difflib.get_close_matches(name, names, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        kind, prefix = ("benchmark", "agrl bench") if group else ("command", "agrl")
        print(f"agrl: unknown {kind} {name!r}{hint} ({prefix} --help lists them)", file=sys.stderr)
        return 2
    module = _load(package, name)
    parser = parser_for(module, group, name)
    prog = parser.prog
    args = parser.parse_args(rest)
    try:
        return int(module.main(args) or 0)
    except _user_errors() as err:
        if os.environ.get("AGRL_DEBUG"):
            raise
        print(f"{prog}: {one_line(err)}", file=sys.stderr)
        return 2


# torch's advice on a refused checkpoint is to load it with weights_only=False, which runs any code in the file:
# never passed on (the checkpoint loader refuses everything but plain data on purpose)
_UNSAFE_ADVICE = re.compile(r"Weights only load failed\..*", re.DOTALL)


def one_line(err: BaseException) -> str:
    """The error's message as one line, without advice that would be unsafe to follow."""
    text = _UNSAFE_ADVICE.sub("refused by the weights-only loader", str(err).strip())
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__


class _Help(argparse.RawDescriptionHelpFormatter):
    """The module docstring and epilog as written; each option's default after its help (when it has one)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "%(default)" in text or action.option_strings == [] or default in (None, False, [], "", argparse.SUPPRESS):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, list) else default
        return f"{text} (default: {shown})".lstrip()


def parser_for(module: ModuleType, group: str, name: str) -> argparse.ArgumentParser:
    """The argument parser of command ``name`` (its module's ``add_arguments``), as ``agrl`` uses it."""
    prog = f"agrl {group} {name}".replace("  ", " ")
    parser = _OneLineParser(prog=prog, description=module.__doc__, formatter_class=_Help)
    module.add_arguments(parser)
    return parser


class _OneLineParser(argparse.ArgumentParser):
    """argparse, but a bad option is one line (``agrl NAME: ...``), not the usage block (``--help`` has that)."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: {message} (--help lists the options)\n")


def _user_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input, not a bug: shown as one line (imported late: the CLI starts fast)."""
    from agrl_ros.checkpoint import CheckpointError
    from agrl_ros.commands._args import UsageError
    from agrl_ros.recording import RecordingError
    from agrl_ros.sweep import GridError

    return (
        UsageError,
        CheckpointError,
        GridError,
        RecordingError,
        FileNotFoundError,
        IsADirectoryError,
        NotADirectoryError,
        PermissionError,
        ValueError,
    )


if __name__ == "__main__":
    sys.exit(main())
