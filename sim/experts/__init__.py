"""Scripted force-reactive experts, one module per task."""

from __future__ import annotations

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


from sim.experts import usb_insertion  # noqa: E402,F401  (registration side effect)

__all__ = ["REGISTRY", "Expert", "make_expert", "register"]
