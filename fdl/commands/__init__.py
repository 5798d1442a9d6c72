"""Subcommands of `fdl`. Each module defines `add_parser(subparsers)`, setting `run(args) -> int` as default."""
