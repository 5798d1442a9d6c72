"""`fdl analyze <analysis> [overlays...] [key=value...]`: analyses of trained runs (trains what is missing first)."""

from __future__ import annotations

import json

from fdl.config import compose, split_cli

ANALYSES = ("force-sensitivity",)


def add_parser(sub) -> None:
    parser = sub.add_parser("analyze", help="analyses of trained runs (force-sensitivity); writes JSON into the run",
                            description="force-sensitivity: on every validation window, how far the stage-2 "
                                        "teacher's chunk moves when the recorded wrench history is replaced by the "
                                        "agnostic mode (and, as a control, by a measured zero wrench), stratified by "
                                        "the true contact force. Writes force_sensitivity.json into the stage-2 run.")
    parser.add_argument("analysis", choices=ANALYSES)
    parser.add_argument("config", nargs="*", help="overlays (smoke, tasks/usb_insertion, baselines/forcevla, a path) "
                                                  "and key=value overrides, applied left to right")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads for the analysis (default: torch's; 1 is often fastest on few shared cores)")
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.analysis import force_sensitivity

    overlays, overrides = split_cli(args.config)
    report = force_sensitivity.run(compose(overlays, overrides), threads=args.threads)
    print(f"force sensitivity of {report['checkpoint']} on {report['windows']} validation windows "
          f"(episodes {report['val_episodes']}):")
    print(force_sensitivity.markdown_table(report))
    print(f"written: {report['path']}")
    print(json.dumps(report))
    return 0
