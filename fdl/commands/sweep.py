"""`fdl sweep <study.yaml> [overlays...] [key=value...] [--trials N] [--storage URL]`: an Optuna
study (fdl.sweeps)."""

from __future__ import annotations

import json

from fdl.config import split_cli


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "sweep",
        help="Optuna study over stage-3 settings (e.g. sweeps/beta_lambda.yaml); "
        "resumes when rerun",
    )
    parser.add_argument(
        "study", help="study file: objective, search space, sampler, pruner, storage"
    )
    parser.add_argument(
        "config",
        nargs="*",
        help="overlays (smoke, tasks/usb_insertion, a path) and key=value "
        "overrides for every trial, applied after the file's base",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help=(
            "finished (complete or pruned) trials the study should hold (default: the "
            "file's n_trials)"
        ),
    )
    parser.add_argument(
        "--storage",
        default=None,
        help="Optuna storage URL shared by workers, e.g. postgresql://user@host/db "
        "(default: the file's, else sqlite in <run.root>/sweeps/<study>/study.db)",
    )
    parser.add_argument(
        "--sampler-seed",
        type=int,
        default=None,
        help="sampler seed (default: the file's); give each worker of a shared study its own",
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.sweeps import run_sweep

    overlays, overrides = split_cli(args.config)
    summary = run_sweep(
        args.study,
        overlays,
        overrides,
        trials=args.trials,
        storage=args.storage,
        sampler_seed=args.sampler_seed,
    )
    print(json.dumps(summary), flush=True)
    return 0
