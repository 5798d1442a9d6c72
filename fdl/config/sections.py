"""Typed settings dataclasses built from a config section (a dict or DictConfig)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import fields


def section_dataclass(
    cls, values: Mapping, section: str, convert: Callable[[str, object], object] | None = None
):
    """cls(**values) after rejecting unknown keys with an error that names them and the valid ones.

    `convert(key, value)` may coerce a value first (e.g. a YAML list into a tuple).
    """
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise KeyError(f"unknown {section} keys {unknown}; valid keys are {sorted(known)}")
    return cls(**{k: (convert(k, v) if convert else v) for k, v in values.items()})
