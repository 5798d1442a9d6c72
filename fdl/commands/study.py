"""`fdl study latency|unseen [overlays...] [key=value...]`: the latency-sensitivity and
unseen-object studies."""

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
from fdl.experiments import LATENCY_TASKS, UNSEEN_TASKS
from fdl.methods import NAMES


def _common(parser) -> None:
    parser.add_argument(
        "config",
        nargs="*",
        help="overlays (smoke, a path) and key=value overrides, left to right; "
        "the base config (the study names its methods)",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help="trials per method, task and latency (default deploy.trials)",
    )
    parser.add_argument(
        "--workers", type=int, default=1, help="worker processes (results do not depend on it)"
    )
    add_batch_argument(parser)
    add_backend_arguments(parser)
    parser.add_argument(
        "--out",
        default=None,
        help="output directory (default <run.root>/studies/<study>/"
        "<tasks>-<env variant>-<profile>)",
    )
    parser.add_argument("--traces", type=int, default=1, help="traced trials per method and task")
    parser.add_argument(
        "--no-train", action="store_true", help="fail instead of training missing runs"
    )


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "study",
        help="latency-sensitivity and unseen-object studies (paper Sec. IV)",
        description="Evaluation studies beside the main comparison; both train what is missing.",
    )
    studies = parser.add_subparsers(dest="study", required=True, metavar="STUDY")
    latency = studies.add_parser(
        "latency",
        help=(
            "success and peak force vs additional reference latency: full, temporal_teacher and "
            "the rivals"
        ),
        description=(
            "ForceDelta-VLA (full), the Temporal Teacher, RTC, training-time RTC and A2C2 on the "
            "insertion tasks (one per platform), an added reference latency "
            "(deploy.additional_latency_s) at every grid point; prints the latency table and "
            "writes plots/latency_sensitivity.png. The last line is a JSON summary."
        ),
    )
    _common(latency)
    add_record_arguments(latency, ("latency",))
    latency.add_argument(
        "--tasks", nargs="+", default=None, help=f"tasks (default: {' '.join(LATENCY_TASKS)})"
    )
    latency.add_argument(
        "--latencies",
        type=float,
        nargs="+",
        default=None,
        metavar="S",
        help=(
            "additional latencies in seconds (default deploy.latency_study_s), e.g. 0 0.05 "
            "0.1 0.15 0.2"
        ),
    )
    latency.add_argument(
        "--methods",
        nargs="+",
        default=None,
        choices=list(NAMES),
        metavar="METHOD",
        help="methods (default: full temporal_teacher rtc rtc_trained a2c2)",
    )
    latency.set_defaults(run=run_latency)
    unseen = studies.add_parser(
        "unseen",
        help=(
            "Table V: full, temporal_teacher, implicit_rdp trained on task.variant, run on "
            "unseen objects"
        ),
        description=(
            "Trains (or reuses) the methods on the training variant of each task (task.variant) "
            "and evaluates them on the `unseen` env variant (deploy.env_variant=unseen); prints "
            "Table V. The last line is a JSON summary."
        ),
    )
    _common(unseen)
    add_record_arguments(unseen, ("unseen",))
    unseen.add_argument(
        "--tasks", nargs="+", default=None, help=f"tasks (default: {' '.join(UNSEEN_TASKS)})"
    )
    unseen.add_argument(
        "--methods",
        nargs="+",
        default=None,
        choices=list(NAMES),
        metavar="METHOD",
        help="methods (default: full temporal_teacher implicit_rdp)",
    )
    unseen.set_defaults(run=run_unseen)


def _config(args):
    for name, value in (("--trials", args.trials), ("--workers", args.workers)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if args.traces < 0:
        raise ValueError("--traces must be >= 0")
    overlays, overrides = split_cli(args.config)
    return compose(overlays, overrides + batch_override(args))


def _summary(report: dict, **extra) -> str:
    from fdl.evaluate import headline

    return json.dumps(
        {
            "study": extra.pop("study"),
            "out": report["out"],
            "methods": report["methods"],
            "tasks": report["tasks"],
            "env_variant": report["env_variant"],
            "trials_per_task": report["trials_per_task"],
            **headline(report),
            **extra,
            "plots": report["plots"],
            "summary": report["files"]["summary"],
            "timing": report["timing"],
        }
    )


def run_latency(args) -> int:
    from fdl.evaluate import print_report
    from fdl.studies import latency_study

    cfg = _config(args)
    with open_backend(args) as backend:
        report = latency_study(
            cfg,
            tasks=args.tasks,
            methods=args.methods,
            latencies=args.latencies,
            trials=args.trials,
            workers=args.workers,
            out=args.out,
            traces=args.traces,
            train=not args.no_train,
            backend=backend,
        )
    print_report(report, tables=("latency",))
    record(args, [report["out"]])
    curves = {
        m: {"latency_s": c["latency_s"], "success": c["success"], "peak_force_n": c["peak_force_n"]}
        for m, c in report["latency"].items()
    }
    print(_summary(report, study="latency", latency=curves))
    return 0


def run_unseen(args) -> int:
    from fdl.evaluate import print_report
    from fdl.studies import unseen_study

    cfg = _config(args)
    with open_backend(args) as backend:
        report = unseen_study(
            cfg,
            tasks=args.tasks,
            methods=args.methods,
            trials=args.trials,
            workers=args.workers,
            out=args.out,
            traces=args.traces,
            train=not args.no_train,
            backend=backend,
        )
    print_report(report, tables=("generalization", "intervals"))
    record(args, [report["out"]])
    print(_summary(report, study="unseen"))
    return 0
