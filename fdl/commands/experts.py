"""`fdl experts`: success rate, peak contact force and completion time of the scripted experts."""

from __future__ import annotations

import argparse
import json

import sim
from sim.controller import SafetyLimits
from sim.env import EnvConfig
from sim.recorder import RecorderConfig, evaluate_expert


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "experts",
        help="evaluate the scripted experts (no cameras, nothing recorded)",
        description="Run the expert of a task on seeds S .. S+N-1. With --json each task "
        "prints one JSON line (task, variant, blind, episodes, success_rate, "
        "mean_peak_force_n (filtered estimate), mean_peak_true_force_n, "
        "mean_completion_s); with --task all the last line is "
        "a JSON list of every task's object.",
    )
    p.add_argument("--task", required=True, help="a task name or 'all' (every task in sim.TASKS)")
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--variant", default="default")
    p.add_argument(
        "--blind", action="store_true", help="replace the wrench the expert feels by zeros"
    )
    p.add_argument(
        "--no-approach-guard",
        dest="approach_guard",
        action="store_false",
        help=(
            "run with the controller's approach guard off (sim.controller.SafetyLimits; on "
            "by default)"
        ),
    )
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    tasks = list(sim.TASKS) if args.task == "all" else [args.task]
    config = RecorderConfig(env=EnvConfig(limits=SafetyLimits(approach_guard=args.approach_guard)))
    results = []
    for task in tasks:
        result = evaluate_expert(
            task,
            args.episodes,
            variant=args.variant,
            blind=args.blind,
            seed=args.seed,
            workers=args.workers,
            progress=True,
            config=config,
        )
        results.append(result)
        print(json.dumps(result) if args.json else _row(result), flush=True)
    if args.task == "all" and args.json:
        print(json.dumps(results))
    return 0


def _row(r: dict) -> str:
    completion = "-" if r["mean_completion_s"] is None else f"{r['mean_completion_s']:.2f} s"
    return (
        f"{r['task']:<24} {r['variant']:<8} {'blind' if r['blind'] else 'force':<6} episodes "
        f"{r['episodes']:>4}  success {r['success_rate']:6.1%}  peak force "
        f"{r['mean_peak_force_n']:6.1f} N (true {r['mean_peak_true_force_n']:6.1f} N)  completion "
        f"{completion}"
    )
