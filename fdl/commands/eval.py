"""`fdl eval [overlays...] [key=value...] --methods M1 M2 ... --trials N`: evaluate methods
in the simulator."""

from __future__ import annotations

import contextlib
import json
import shlex

from fdl.config import compose, split_cli
from fdl.methods import NAMES


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "eval",
        help=(
            "evaluate methods in the simulator (paired seeds, simulated latencies); trains what "
            "is missing"
        ),
        description=(
            "Runs each method (docs/architecture.md sec. 6) on the same evaluation seeds "
            "(deploy.seed_base + 1000 * task index + trial, disjoint from the training seeds) "
            "with simulated teacher/student latencies (deploy.*), after training whatever the "
            "methods need. Writes trials.json/.csv, summary.json (bootstrap intervals), "
            "tables.md, plots/, traces/, videos/ and tb/ into --out (default "
            "<run.root>/eval/<tasks>-<env variant>-<profile>), prints the comparison tables and "
            "the plot paths; the last line is a JSON summary."
        ),
    )
    parser.add_argument(
        "config",
        nargs="*",
        help="overlays (smoke, tasks/usb_insertion, a path) and key=value "
        "overrides, applied left to right; no ablation/baseline overlays: "
        "name the methods instead",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        required=True,
        choices=list(NAMES),
        metavar="METHOD",
        help=f"methods to compare: {', '.join(NAMES)}",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help="trials per method and task (default deploy.trials)",
    )
    parser.add_argument(
        "--workers", type=int, default=1, help="worker processes (results do not depend on it)"
    )
    add_batch_argument(parser)
    add_backend_arguments(parser)
    parser.add_argument("--out", default=None, help="output directory")
    parser.add_argument(
        "--tasks", nargs="+", default=None, help="tasks (default: task.name); each needs its runs"
    )
    parser.add_argument(
        "--traces",
        type=int,
        default=1,
        help="trials per method and task that record a per-tick "
        "trace (plots/trace_<method>.png uses one)",
    )
    parser.add_argument(
        "--videos", type=int, default=0, help="trials per method and task saved as GIF videos"
    )
    parser.add_argument(
        "--latency-study",
        action="store_true",
        help=(
            "also run the latency study's methods (full, temporal_teacher, rtc, rtc_trained, "
            "a2c2) at every additional latency"
        ),
    )
    parser.add_argument(
        "--latencies",
        type=float,
        nargs="+",
        default=None,
        help="additional latencies (s) of the study (default deploy.latency_study_s)",
    )
    parser.add_argument(
        "--latency-trials",
        type=int,
        default=None,
        help="trials per task and latency (default --trials)",
    )
    parser.add_argument(
        "--no-train", action="store_true", help="fail instead of training missing runs"
    )
    add_record_arguments(parser, ("table2", "table4", "latency", "unseen"))
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.evaluate import evaluate, headline, input_audit, print_report

    overlays, overrides = split_cli(args.config)
    cfg = compose(overlays, overrides + batch_override(args))
    for name, value in (
        ("--trials", args.trials),
        ("--workers", args.workers),
        ("--latency-trials", args.latency_trials),
    ):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if args.traces < 0 or args.videos < 0:
        raise ValueError("--traces and --videos must be >= 0")
    with open_backend(args) as backend:
        report = evaluate(
            cfg,
            args.methods,
            tasks=args.tasks,
            trials=args.trials,
            workers=args.workers,
            out=args.out,
            traces=args.traces,
            videos=args.videos,
            latency_study=args.latency_study,
            latencies=args.latencies,
            latency_trials=args.latency_trials,
            train=not args.no_train,
            backend=backend,
        )
    print_report(report)
    record(args, [report["out"]])
    summary = {
        "out": report["out"],
        "methods": report["methods"],
        "tasks": report["tasks"],
        "env_variant": report["env_variant"],
        "trials_per_task": report["trials_per_task"],
        **headline(report),
        "peak_force_all_trials_n": {
            m: _pooled_peak(tasks) for m, tasks in report["summaries"].items()
        },
        **input_audit(report),
        "plots": report["plots"],
        "summary": report["files"]["summary"],
        "timing": report["timing"],
    }
    print(json.dumps(summary))
    return 0


def _pooled_peak(per_task: dict) -> float | None:
    """Mean peak force over ALL trials of a method (not only the successful ones),
    pooled over its tasks."""
    total = sum(
        s["peak_force_all_n"]["mean"] * s["peak_force_all_n"]["n"]
        for s in per_task.values()
        if s["n"]
    )
    n = sum(s["peak_force_all_n"]["n"] for s in per_task.values())
    return total / n if n else None


def add_record_arguments(parser, tables: tuple[str, ...]) -> None:
    """--record TABLE and --results DIR (fdl eval, fdl ablations, fdl study): the committed
    records of the run."""
    what = (
        "also write each cell's committed record under --results (fdl report builds RESULTS.md "
        "from them)"
    )
    if len(tables) == 1:  # the command's own table
        parser.add_argument(
            "--record",
            action="store_const",
            const=tables[0],
            default=None,
            help=f"{what}, {tables[0]}",
        )
    else:
        parser.add_argument(
            "--record", default=None, choices=tables, help=f"{what}, as cells of this table"
        )
    parser.add_argument(
        "--results", default="results", help="the records' directory (default results)"
    )


def record(args, eval_dirs: list[str]) -> None:
    """Write the records of the finished evaluations in eval_dirs when --record names a table."""
    if not args.record:
        return
    from fdl.evaluate import records

    command = shlex.join(["fdl", *args.argv])
    for eval_dir in eval_dirs:
        for path in records.write(eval_dir, args.record, args.results, command):
            print(f"recorded {path}")


def add_batch_argument(parser) -> None:
    """--batch: the lockstep width of an evaluation (deploy.batch)."""
    parser.add_argument(
        "--batch",
        type=int,
        default=None,
        help="trials stepped in lockstep with batched networks (default deploy.batch; 1: one at a "
        "time, the unbatched path); the width is part of the result: another width gives other "
        "trials of the same distribution (docs/reproducibility.md)",
    )


def add_backend_arguments(parser) -> None:
    """--backend and --address (fdl eval, fdl ablations, fdl study)."""
    parser.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="where the trials run: local (this machine, --workers processes) or ray (Ray tasks on "
        "the cluster at --address, else on a local Ray of --workers CPUs started for the "
        "command; needs pip install -e '.[ray]'); results do not depend on it",
    )
    parser.add_argument(
        "--address",
        default=None,
        help=(
            "the Ray cluster (`ray start --head` prints its address; auto: the one running on "
            "this machine); every node must see run.root and data.root at the same path"
        ),
    )


def open_backend(args):
    """A context manager giving the trials' backend: None (local) or a
    fdl.evaluate.ray_backend.RayBackend.

    Fails at once, before anything trains, where Ray is missing or --address is given
    without --backend ray."""
    if args.address is not None and args.backend != "ray":
        raise ValueError("--address names a Ray cluster: add --backend ray")
    if args.backend == "local":
        return contextlib.nullcontext()
    from fdl.evaluate.ray_backend import RayBackend

    return RayBackend(args.address, num_cpus=args.workers)


def batch_override(args) -> list[str]:
    """--batch as the deploy.batch override (validated by the schema)."""
    return [] if args.batch is None else [f"deploy.batch={args.batch}"]
