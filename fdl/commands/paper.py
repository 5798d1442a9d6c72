"""`fdl paper PROFILE [key=value...] --tables T... --seeds S...`: the tables of record."""

from __future__ import annotations

import json
import shlex

from fdl.commands.eval import add_backend_arguments, open_backend
from fdl.config import split_cli


def add_parser(sub) -> None:
    from fdl.paper import TABLES

    parser = sub.add_parser(
        "paper",
        help="compute the paper's table cells whose records are missing or stale (resumable)",
        description="Plans every cell (table, task, method, model seed, latency) of --tables "
        "against the records under --results: a cell is done when its record has the config "
        "digest, code digest, library versions and evaluation seeds it would have now. Prints "
        "each group's cells and an estimate of the remaining compute from the records' timings, "
        "then (unless --dry-run) evaluates the cells that are not done, one (table, task, model "
        "seed) group at a time, training what they need and writing each group's records as soon "
        "as it ends. Table IV: fdl ablations --record. The last line is a JSON summary.",
    )
    parser.add_argument(
        "config",
        nargs="+",
        help="the profile overlay (small, paper, ...), then key=value overrides",
    )
    parser.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="model seeds")
    parser.add_argument("--tasks", nargs="+", default=None, help="only these of each table's tasks")
    parser.add_argument(
        "--methods", nargs="+", default=None, help="only these of each table's methods"
    )
    parser.add_argument("--trials", type=int, default=20, help="paired trials per cell")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument(
        "--keep-stale",
        action="store_true",
        help="compute only the missing cells; stale records stay (and stay marked stale)",
    )
    parser.add_argument("--dry-run", action="store_true", help="plan and estimate only")
    add_backend_arguments(parser)
    parser.add_argument(
        "--results", default="results", help="the records' directory (default results)"
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.evaluate import records
    from fdl.paper import compute, describe, estimate, plan, to_compute

    overlays, overrides = split_cli(args.config)
    if len(overlays) != 1:
        raise ValueError(
            f"fdl paper takes one profile overlay (small, paper, ...), got {overlays or 'none'}: "
            "each table chooses its tasks itself (--tasks narrows them)"
        )
    if args.trials < 1 or args.workers < 1:
        raise ValueError("--trials and --workers must be >= 1")
    profile = overlays[0]
    cells = plan(
        args.tables,
        profile,
        seeds=args.seeds,
        tasks=args.tasks,
        methods=args.methods,
        overrides=overrides,
        trials=args.trials,
        results=args.results,
    )
    todo = to_compute(cells, args.keep_stale)
    cost = estimate(todo, records.load(args.results), profile, args.trials)
    print(describe(cells, cost), flush=True)
    written = []
    if not args.dry_run:
        with open_backend(args) as backend:
            written = compute(
                todo,
                profile,
                overrides=overrides,
                trials=args.trials,
                results=args.results,
                command=shlex.join(["fdl", *args.argv]),
                workers=args.workers,
                backend=backend,
            )
    counts = {s: sum(c.status == s for c in cells) for s in ("done", "stale", "missing")}
    print(json.dumps({"cells": len(cells), **counts, "estimate": cost, "recorded": len(written)}))
    return 0
