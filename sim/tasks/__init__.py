"""The single-arm contact-rich task suite, one module per task."""

from __future__ import annotations

from sim.tasks.base import EpisodeParams, StartPose, Task

REGISTRY: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    REGISTRY[cls.name] = cls
    return cls


def make_task(name: str, variant: str = "default") -> Task:
    if name not in REGISTRY:
        raise ValueError(f"unknown task {name!r}; available tasks: {sorted(REGISTRY)}")
    return REGISTRY[name](variant)


from sim.tasks import usb_insertion  # noqa: E402,F401  (registration side effect)

__all__ = ["REGISTRY", "EpisodeParams", "StartPose", "Task", "make_task", "register"]
