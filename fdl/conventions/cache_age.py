"""The cache-age distribution: the ages t - t_k (s) a student was trained on and the ones
deployment feeds it.

    s = age_summary(ages (N,))
        -> {"n", "min", "max", "quantiles": {"0.5": ...}, "histogram": {"edges", "counts"}}
    f = outside_range(ages (N,), trained=s)
        -> {"below", "above", "outside"}   fractions of ages outside [min, max]

The age of a correction is its cache age t - t_k, the first timing feature (fdl.conventions.timing):
in training that of every stage-3 sample (fdl.data.schedule), at deployment the one the executed
student query was given (t_s - t_k, fdl.deploy.executor). Histograms use fixed BIN_S bins from 0, so
any two summaries compare bin for bin. Summaries are plain floats and lists (JSON and
weights-only checkpoints).
"""

from __future__ import annotations

import math

import numpy as np

QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
BIN_S = 0.02  # histogram bin width (s)


def histogram_edges(max_age_s: float) -> np.ndarray:
    """(B + 1,) bin edges 0, BIN_S, ... up to the first edge above max_age_s."""
    n = max(1, math.floor(max(float(max_age_s), 0.0) / BIN_S + 1e-9) + 1)
    return np.arange(n + 1) * BIN_S


def age_summary(ages) -> dict:
    """Count, range, QUANTILES and the BIN_S histogram of (N,) ages in s;
    min/max/quantiles None when N = 0."""
    a = np.asarray(ages, np.float64).reshape(-1)
    if a.size == 0:
        return {
            "n": 0,
            "min": None,
            "max": None,
            "quantiles": {str(q): None for q in QUANTILES},
            "histogram": {"edges": [], "counts": []},
        }
    edges = histogram_edges(a.max())
    counts, _ = np.histogram(a, bins=edges)
    return {
        "n": int(a.size),
        "min": float(a.min()),
        "max": float(a.max()),
        "quantiles": {
            str(q): float(v) for q, v in zip(QUANTILES, np.quantile(a, QUANTILES), strict=True)
        },
        "histogram": {"edges": [round(float(e), 6) for e in edges], "counts": counts.tolist()},
    }


def outside_range(ages, trained: dict | None, tol: float = 1e-6) -> dict:
    """Fractions of (N,) ages below the trained min, above the trained max, and either;
    None without a range."""
    a = np.asarray(ages, np.float64).reshape(-1)
    if trained is None or trained.get("max") is None or a.size == 0:
        return {"below": None, "above": None, "outside": None}
    below, above = a < trained["min"] - tol, a > trained["max"] + tol
    return {
        "below": float(below.mean()),
        "above": float(above.mean()),
        "outside": float((below | above).mean()),
    }
