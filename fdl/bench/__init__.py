"""Benchmarks: each module measures one part and returns a JSON-able dict
(`fdl bench <name> --json`)."""
