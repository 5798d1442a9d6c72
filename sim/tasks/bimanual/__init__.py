"""The bimanual tasks: two Pandas on one table (sim.tasks.bimanual.base), one module per task."""

from __future__ import annotations

import importlib
import pkgutil

for _module in pkgutil.iter_modules(__path__):
    if _module.name != "base":
        importlib.import_module(f"{__name__}.{_module.name}")
