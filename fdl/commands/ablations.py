"""`fdl ablations [overlays...] [key=value...] [--tasks T ...] [--profile P] [--trials N]
[--workers W] [--dry-run]`."""

from __future__ import annotations

import json

from fdl.commands.eval import (
    add_backend_arguments,
    add_batch_argument,
    add_record_arguments,
    batch_override,
    open_backend,
    record,
)
from fdl.config import compose, split_cli
from fdl.experiments import ABLATION_TASKS


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "ablations",
        help=(
            "the variant matrix (docs/architecture.md sec. 6): train what is missing, evaluate, "
            "Tables II, IV"
        ),
        description=(
            "Expands the variants (full; one per overlay in configs/ablations/ and "
            "configs/baselines/, retrained from stage 3 or stage 1; the execution-only methods of "
            "fdl.methods, which reuse the full model), trains only the runs that are unfinished, "
            "evaluates every (variant, task) cell on the same paired seeds and writes Table II "
            "(main comparison), Table IV (ablations), paired differences and intervals under "
            "<run.root>/ablations/<profile>/. Finished cells are skipped on rerun (resumable "
            "after a kill). The last line is a JSON summary."
        ),
    )
    parser.add_argument(
        "config",
        nargs="*",
        help="overlays (tasks/usb_insertion, a path) and key=value overrides, "
        "applied left to right after --profile; no ablation/baseline "
        "overlays (the matrix adds them; use --variants to choose)",
    )
    parser.add_argument(
        "--profile", default=None, help="profile overlay applied first (smoke, small, paper)"
    )
    parser.add_argument(
        "--tasks",
        nargs="+",
        default=None,
        help="tasks (default: the task the config names with a tasks/ overlay or task.name=, else "
        f"the paper's ablation tasks: {' '.join(ABLATION_TASKS)})",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help="trials per variant and task (default deploy.trials)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="worker processes per cell (results do not depend on it)",
    )
    add_batch_argument(parser)
    add_backend_arguments(parser)
    add_record_arguments(parser, ("table4",))
    parser.add_argument(
        "--variants",
        nargs="+",
        default=None,
        metavar="VARIANT",
        help="evaluate only these variants (full is always included)",
    )
    parser.add_argument(
        "--traces", type=int, default=1, help="traced trials per cell (trace plot per variant)"
    )
    parser.add_argument("--videos", type=int, default=0, help="trials per cell saved as GIF videos")
    parser.add_argument(
        "--no-train", action="store_true", help="fail instead of training unfinished runs"
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help=(
            "print the matrix (variant, kind, runs trained or reused, cell status) and a JSON "
            "line with the variant names; trains and writes nothing"
        ),
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl import ablation_matrix
    from fdl.evaluate import headline, print_report

    overlays, overrides = split_cli(args.config)
    cfg = compose(
        ([args.profile] if args.profile else []) + overlays, overrides + batch_override(args)
    )
    for name, value in (("--trials", args.trials), ("--workers", args.workers)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if args.traces < 0 or args.videos < 0:
        raise ValueError("--traces and --videos must be >= 0")
    named = any(c.startswith(("tasks/", "task.name=")) for c in args.config)
    tasks = list(dict.fromkeys(args.tasks or ([str(cfg.task.name)] if named else ABLATION_TASKS)))
    trials = int(cfg.deploy.trials if args.trials is None else args.trials)
    matrix = ablation_matrix.select(ablation_matrix.expand(cfg), args.variants)
    if args.dry_run:
        cells = ablation_matrix.plan_cells(cfg, matrix, tasks, trials)
        print(ablation_matrix.describe(cells))
        done = [f"{c.variant.name}/{c.task}" for c in cells if c.done]
        print(
            f"{len(cells)} cells ({len(done)} finished), {trials} trials each; tables in "
            f"{ablation_matrix.report_dir(cfg, tasks, trials)}"
        )
        print(
            json.dumps(
                {
                    "variants": [v.name for v in matrix],
                    "kinds": {v.name: v.label for v in matrix},
                    "tasks": tasks,
                    "trials_per_task": trials,
                    "profile": str(cfg.run.profile),
                    "finished": done,
                    "out": str(ablation_matrix.report_dir(cfg, tasks, trials)),
                }
            )
        )
        return 0
    with open_backend(args) as backend:
        report = ablation_matrix.run_ablations(
            cfg,
            tasks=tasks,
            trials=trials,
            workers=args.workers,
            variants=args.variants,
            traces=args.traces,
            videos=args.videos,
            train=not args.no_train,
            backend=backend,
        )
    print_report(report)
    record(args, [c["dir"] for c in report["cells"]])
    print(
        json.dumps(
            {
                "out": report["out"],
                "variants": report["methods"],
                "tasks": report["tasks"],
                "trials_per_task": report["trials_per_task"],
                "evaluated": report["evaluated"],
                "skipped": report["skipped"],
                **headline(report),
                "tables": report["files"]["tables"],
                "summary": report["files"]["summary"],
                "timing": report["timing"],
            }
        )
    )
    return 0
