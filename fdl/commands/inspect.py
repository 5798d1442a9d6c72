"""`fdl inspect`: summarize a demonstration dataset and optionally plot one episode."""

from __future__ import annotations

import argparse

from fdl.inspection import check_episode, check_plot_path, format_summary, plot_episode, summarize
from sim.dataset import Dataset


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="summarize a dataset; --plot draws forces and camera frames",
        description="Validate a dataset, print its episodes, durations, measured stream rates, "
        "keys and cameras; with --plot write a PNG of one episode.",
    )
    p.add_argument("path", help="dataset directory")
    p.add_argument(
        "--episode",
        type=int,
        default=None,
        help=(
            "episode index to plot, 0..episodes-1 in seed order (default 0); an index out of "
            "range is an error, with or without --plot"
        ),
    )
    p.add_argument(
        "--plot",
        metavar="OUT.png",
        help=(
            "write a PNG of the episode's forces and camera frames; OUT.png's directory must "
            "already exist (no directory is created: an error says which one is missing)"
        ),
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    dataset = Dataset(args.path)
    dataset.validate()
    # every input is checked before anything is printed or written
    episode = 0 if args.episode is None else args.episode
    if args.episode is not None or args.plot:
        check_episode(dataset, episode)
    plot = check_plot_path(args.plot) if args.plot else None
    print(format_summary(summarize(dataset)))
    if plot is not None:
        print(f"plot: {plot_episode(dataset.load(episode), plot)}")
    return 0
