"""`fdl inspect`: summarize a demonstration dataset and optionally plot one episode."""

from __future__ import annotations

import argparse

from fdl.inspect import format_summary, plot_episode, summarize
from sim.dataset import Dataset


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("inspect", help="summarize a dataset; --plot draws forces and camera frames",
                              description="Validate a dataset, print its episodes, durations, measured stream rates, "
                                          "keys and cameras; with --plot write a PNG of one episode.")
    p.add_argument("path", help="dataset directory")
    p.add_argument("--episode", type=int, default=0, help="episode index (seed order) to plot")
    p.add_argument("--plot", metavar="OUT.png", help="write a PNG of the episode's forces and camera frames")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    dataset = Dataset(args.path)
    dataset.validate()
    print(format_summary(summarize(dataset)))
    if args.plot:
        print(f"plot: {plot_episode(dataset.load(args.episode), args.plot)}")
    return 0
