"""The contact-rich task suite, one module per task: the single-arm tasks here, the bimanual
ones in `bimanual/`.

Registration order is the order of sim.TASKS (evaluation seeds depend on a task's index in it): the
single-arm modules first, then the bimanual package, so adding bimanual tasks moves
no single-arm index.
"""

from __future__ import annotations

import importlib
import math
import pkgutil

from sim.tasks.base import EpisodeParams, StartPose, Task

REGISTRY: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Add a task class to the suite; it must declare a finite damage limit (success by
    forcing is failure)."""
    limit = getattr(cls, "damage_limit_n", None)
    if not (isinstance(limit, (int, float)) and math.isfinite(limit) and limit > 0):
        raise TypeError(
            f"task {cls.__name__} declares damage_limit_n={limit!r}: every task needs a finite "
            "damage limit > 0 (N of true contact force), grounded in what the real parts tolerate"
        )
    REGISTRY[cls.name] = cls
    return cls


def make_task(name: str, variant: str = "default") -> Task:
    if name not in REGISTRY:
        raise ValueError(f"unknown task {name!r}; available tasks: {sorted(REGISTRY)}")
    return REGISTRY[name](variant)


# Every module of this package defines and registers one task; the bimanual package (its own
# modules) comes last.
for _module in sorted(pkgutil.iter_modules(__path__), key=lambda m: (m.ispkg, m.name)):
    if _module.name != "base":
        importlib.import_module(f"{__name__}.{_module.name}")

__all__ = ["REGISTRY", "EpisodeParams", "StartPose", "Task", "make_task", "register"]
