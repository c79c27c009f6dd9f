"""The `agrl` command line.

One general mechanism: ``agrl NAME ...`` runs ``agrl_ros.commands.NAME`` and ``agrl bench NAME ...`` runs
``agrl_ros.benchmarks.NAME``. Each such module has a docstring (its first line is the help text),
``add_arguments(parser)`` and ``main(args) -> int``. Modules are imported only when chosen, so the
command starts fast and a broken optional module cannot break the others.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from types import ModuleType

GROUPS = {"": "agrl_ros.commands", "bench": "agrl_ros.benchmarks"}


def _names(package: str) -> list[str]:
    module = importlib.import_module(package)
    return sorted(m.name for m in pkgutil.iter_modules(module.__path__) if not m.name.startswith("_"))


def _load(package: str, name: str) -> ModuleType:
    return importlib.import_module(f"{package}.{name.replace('-', '_')}")


def _usage(group: str) -> str:
    package = GROUPS[group]
    prefix = f"agrl {group} " if group else "agrl "
    lines = [f"usage: {prefix}NAME [options]   ({prefix}NAME --help for its options)", "", "names:"]
    names = _names(package)
    if not group:
        names = ["bench", *names]
    for name in names:
        if not group and name == "bench":
            lines.append("  bench      benchmarks: " + ", ".join(_names(GROUPS["bench"])))
            continue
        doc = (_load(package, name).__doc__ or "").strip().splitlines()
        lines.append(f"  {name.replace('_', '-'):<10} {doc[0] if doc else ''}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    group = ""
    if argv and argv[0] == "bench":
        group, argv = "bench", argv[1:]
    if not argv or argv[0] in {"-h", "--help"}:
        print(_usage(group))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    package = GROUPS[group]
    if name.replace("-", "_") not in _names(package):
        print(f"agrl: unknown {'benchmark' if group else 'command'} {name!r}\n\n{_usage(group)}", file=sys.stderr)
        return 2
    module = _load(package, name)
    prog = f"agrl {group} {name}".replace("  ", " ")
    parser = argparse.ArgumentParser(prog=prog, description=module.__doc__)
    module.add_arguments(parser)
    return int(module.main(parser.parse_args(rest)) or 0)


if __name__ == "__main__":
    sys.exit(main())
