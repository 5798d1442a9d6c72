"""Asynchronous deployment (docs/architecture.md sec. 4 "Executor", paper Sec. III-E):
reference cache and executor.

Simulator-free: the loop that drives a simulator (or a robot) passes the clock in. See
fdl.deploy.executor for the contract (pairing, validity, clipping, variants).
"""

from fdl.deploy.executor import (
    Command,
    Composition,
    CorrectionClip,
    Executor,
    ExecutorConfig,
    StudentQuery,
)
from fdl.deploy.reference import CachedReference, Reference, ReferenceCache

__all__ = [
    "CachedReference",
    "Command",
    "Composition",
    "CorrectionClip",
    "Executor",
    "ExecutorConfig",
    "Reference",
    "ReferenceCache",
    "StudentQuery",
]
