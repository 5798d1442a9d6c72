"""The latency study's cache-age report: the ages deployment fed the student next to the
ones it was trained on.

    trained = {(method, task): trained_cache_age(student_ckpt)}
        # the summary its stage-3 checkpoint records
    report = cache_age_report(trials, trained)
        -> {"bin_s", "quantiles", "groups": [...]}   (cache_age.json)
        group = {"method", "task", "training": summary | None, "points": [{"additional_latency_s",
                 "trials", "deployed": summary, "fraction": {"below", "above", "outside"},
                 "corrections_beyond_range", "stale_reference_ticks"}]}

A summary is fdl.conventions.cache_age.age_summary (count, range, quantiles, histogram on fixed
bins). The deployed ages of a study point pool every trial of that method, task and additional
latency: one age per tick a student correction commanded (TrialResult.cache_ages, fdl.deploy.loop).
`fraction` is the share of those corrections outside the trained [min, max] (None where the
checkpoint records no range); the counts are sums of the per-trial counts (fdl.evaluate.metrics).
"""

from __future__ import annotations

import numpy as np

from fdl import checkpoints
from fdl.conventions.cache_age import BIN_S, QUANTILES, age_summary, outside_range
from fdl.evaluate.metrics import TrialResult, by_key


def trained_cache_age(student_ckpt: str | None) -> dict | None:
    """The training cache-age summary a stage-3 checkpoint records (None: no student, or a
    checkpoint before it)."""
    return None if student_ckpt is None else checkpoints.load(student_ckpt).get("cache_age")


def cache_age_report(
    trials: list[TrialResult], trained: dict[tuple[str, str], dict | None]
) -> dict:
    """Per (method, task) of `trained` (the methods with a student): training ages and
    each latency point's."""
    groups = []
    for (method, task), training in trained.items():
        rows = [t for t in trials if t.method == method and t.task == task]
        points = []
        for (lat,), group in sorted(by_key(rows, "additional_latency_s").items()):
            ages = np.concatenate(
                [
                    np.asarray(t.cache_ages if t.cache_ages is not None else [], np.float64)
                    for t in group
                ]
            )
            points.append(
                {
                    "additional_latency_s": lat,
                    "trials": len(group),
                    "deployed": age_summary(ages),
                    "fraction": outside_range(ages, training),
                    "corrections_beyond_range": sum(int(t.corrections_beyond_range) for t in group),
                    "stale_reference_ticks": sum(int(t.stale_reference_ticks) for t in group),
                }
            )
        groups.append({"method": method, "task": task, "training": training, "points": points})
    return {"bin_s": BIN_S, "quantiles": list(QUANTILES), "groups": groups}
