"""`fdl train <stage> [overlays...] [key=value...]`: train a stage (and whatever
upstream is unfinished)."""

from __future__ import annotations

import json

from fdl.config import compose, split_cli


def add_parser(sub) -> None:
    parser = sub.add_parser("train", help="train a stage; upstream stages run first if unfinished")
    parser.add_argument("stage", choices=["stage1", "stage2", "stage3"])
    parser.add_argument(
        "config",
        nargs="*",
        help="overlays (smoke, tasks/usb_insertion, baselines/forcevla, a path) "
        "and key=value overrides, applied left to right",
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.training import ensure

    overlays, overrides = split_cli(args.config)
    metrics = ensure(args.stage, compose(overlays, overrides))
    print(json.dumps(metrics))
    return 0
