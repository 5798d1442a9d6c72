"""Scripted force-reactive experts, one module per task."""

from __future__ import annotations

import importlib
import pkgutil

from sim.experts.base import Expert

REGISTRY: dict[str, type[Expert]] = {}


def register(task: str):
    def wrap(cls: type[Expert]) -> type[Expert]:
        REGISTRY[task] = cls
        return cls

    return wrap


def make_expert(task: str, *, blind: bool = False, seed: int = 0) -> Expert:
    if task not in REGISTRY:
        raise ValueError(f"no expert for task {task!r}; available: {sorted(REGISTRY)}")
    return REGISTRY[task](blind=blind, seed=seed)


# Every module of this package defines and registers the expert of one task.
for _module in sorted(pkgutil.iter_modules(__path__), key=lambda m: (m.ispkg, m.name)):
    if _module.name != "base":
        importlib.import_module(f"{__name__}.{_module.name}")

__all__ = ["REGISTRY", "Expert", "make_expert", "register"]
