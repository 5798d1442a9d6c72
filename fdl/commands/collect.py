"""`fdl collect`: record expert demonstrations into a dataset directory (resumable)."""

from __future__ import annotations

import argparse
import json

from sim.recorder import RecorderConfig, collect


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect",
        help="record expert demonstrations (HDF5, resumable)",
        description="Record the first N successful expert episodes (seeds S, S+1, ...) into "
        "OUT. Rerunning the same command resumes. The last output line is a JSON "
        "summary: task, variant, episodes, attempted, success_rate, sim_seconds, "
        "wall_seconds.",
    )
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, required=True, help="episodes the dataset should hold")
    p.add_argument("--out", required=True, help="dataset directory (created if missing)")
    p.add_argument("--variant", default="default", help="task variant, e.g. default or unseen")
    p.add_argument(
        "--workers", type=int, default=1, help="worker processes (the result does not depend on it)"
    )
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument(
        "--keep-failed", action="store_true", help="store failed episodes too (success=False)"
    )
    p.add_argument("--blind", action="store_true", help="the expert runs without force feedback")
    p.add_argument("--image-size", type=int, default=96, help="square camera image size in pixels")
    p.add_argument(
        "--no-approach-guard",
        dest="approach_guard",
        action="store_false",
        help=(
            "collect with the controller's approach guard off (sim.controller.SafetyLimits; on "
            "by default)"
        ),
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.image_size < 8:
        raise ValueError(f"--image-size must be at least 8 pixels, got {args.image_size}")
    summary = collect(
        args.task,
        args.episodes,
        args.out,
        variant=args.variant,
        workers=args.workers,
        seed=args.seed,
        keep_failed=args.keep_failed,
        blind=args.blind,
        progress=True,
        config=RecorderConfig.with_image_size(args.image_size, args.approach_guard),
    )
    print(json.dumps(summary))
    return 0
