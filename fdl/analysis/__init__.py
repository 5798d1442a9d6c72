"""Analyses of trained runs: each module computes one report (`fdl analyze <name>`) and writes it
as JSON into a run."""
