"""The `fdl` command line: one subcommand per module in fdl/commands (each exposes `add_parser`).

The subcommands import their heavy modules lazily, inside `run` (see fdl/commands/__init__.py).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from fdl import commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fdl", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{module.name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv  # the command as given (a record names the command that made it)
    try:
        return int(args.run(args) or 0)
    # bad input, a missing optional package (fdl.deploy.onnx_student.require) or a peer that never
    # answered (a teacher server): one clear line, no traceback
    except (ValueError, FileNotFoundError, ModuleNotFoundError, TimeoutError) as err:
        print(f"fdl {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
