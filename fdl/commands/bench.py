"""`fdl bench <target> --json`: run one benchmark module of fdl/bench and print its figures."""

from __future__ import annotations

import importlib
import json
import pkgutil

from fdl import bench


def _targets() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(bench.__path__))


def add_parser(sub) -> None:
    parser = sub.add_parser("bench", help="benchmarks that print JSON")
    parser.add_argument("target", choices=_targets())
    parser.add_argument(
        "--json", action="store_true", help="end with one JSON line (always printed)"
    )
    parser.add_argument(
        "--episodes", type=int, default=3, help="episodes per task where applicable"
    )
    parser.add_argument("--tasks", nargs="*", default=None, help="tasks to measure (default: all)")
    parser.add_argument(
        "--batch",
        type=int,
        default=None,
        help="lockstep batch width where applicable (default deploy.batch)",
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    module = importlib.import_module(f"{bench.__name__}.{args.target}")
    # every bench module's measure(**kwargs) takes the command's options and ignores
    # those it does not use
    result = module.measure(episodes=args.episodes, tasks=args.tasks, batch=args.batch)
    for key, value in result.items():
        if not isinstance(value, dict):
            print(f"{key}: {value}")
    print(json.dumps(result))
    return 0
