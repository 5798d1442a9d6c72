"""Subcommands of `fdl`. Each module defines `add_parser(subparsers)`, setting
`run(args) -> int` as default.

Lazy imports: building the parser imports every module here, so a module imports at its top only
what is light (fdl.config, fdl.methods, fdl.inspection, sim's recorder and dataset); the torch-heavy
layers (fdl.training, fdl.evaluate, fdl.ablation_matrix, fdl.studies, fdl.sweeps, fdl.analysis,
fdl.bench) are imported inside the `run` function of the command that needs them, so `fdl --help`
stays fast. These are the only imports of fdl inside functions in fdl (tests/test_layers.py counts
them in the import graph all the same).
"""
