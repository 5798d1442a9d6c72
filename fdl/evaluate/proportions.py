"""Intervals and tests for success rates at the sample sizes of this project
(n = 20 trials per cell).

    clopper_pearson(successes, n, confidence) -> (low, high)   exact interval of one rate
    newcombe_paired(both, only_a, only_b, neither, confidence)
                                              -> (low, high)   of rate(a) - rate(b), paired
    mcnemar_p(only_a, only_b)                 -> exact two-sided p of rate(a) == rate(b), paired
    holm(p_values)                            -> Holm-Bonferroni adjusted p-values, same order

Why these. A percentile bootstrap of 20 Bernoulli trials collapses to a point at 0/20 and 20/20 and
under-covers near 0 and 1. Clopper-Pearson inverts two one-sided binomial tests: its coverage is at
least the nominal level for every p and n (it is conservative), where Wilson's score interval,
shorter, dips below it (about 92 % at n = 20, p = 0.05). A paired difference (the same seeds for
both methods) uses Newcombe's hybrid score method (his method 10: Wilson limits of both margins
combined with the phi correlation of the pairs), which stays wide at 0 and n and keeps the pairing;
its test is McNemar's exact test on the discordant pairs. A table compares several methods with one
reference: its family of p-values is corrected with Holm's step-down method, which controls the
family-wise error without assuming independence.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return float(stats.norm.ppf(0.5 + confidence / 2.0))


def _count(name: str, value) -> int:
    if isinstance(value, bool) or int(value) != value or value < 0:
        raise ValueError(f"{name} must be a count (a non-negative integer), got {value!r}")
    return int(value)


def clopper_pearson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval of a rate from `successes` of `n` trials."""
    k, n = _count("successes", successes), _count("n", n)
    if n == 0 or k > n:
        raise ValueError(f"need 0 <= successes <= n and n > 0, got {k} of {n}")
    alpha = 1.0 - confidence
    _z(confidence)
    low = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2.0, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1.0 - alpha / 2.0, k + 1, n - k))
    return low, high


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval of a rate (the margins of newcombe_paired)."""
    z = _z(confidence)
    p = successes / n
    centre, spread = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    scale = 1 + z * z / n
    return max(0.0, (centre - spread) / scale), min(1.0, (centre + spread) / scale)


def newcombe_paired(
    both: int, only_a: int, only_b: int, neither: int, confidence: float = 0.95
) -> tuple[float, float]:
    """Interval of rate(a) - rate(b) from paired outcomes: trials both succeed in, only
    a, only b, neither."""
    a, b, c, d = (
        _count(k, v)
        for k, v in (("both", both), ("only_a", only_a), ("only_b", only_b), ("neither", neither))
    )
    n = a + b + c + d
    if n == 0:
        raise ValueError("no paired trials")
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson(a + b, n, confidence)
    l2, u2 = wilson(a + c, n, confidence)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    phi = 0.0 if margins == 0 else (a * d - b * c) / math.sqrt(margins)
    delta = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    epsilon = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    difference = p1 - p2
    return max(-1.0, difference - delta), min(1.0, difference + epsilon)


def mcnemar_p(only_a: int, only_b: int) -> float:
    """McNemar's exact two-sided p-value from the discordant pairs (1.0 without any)."""
    b, c = _count("only_a", only_a), _count("only_b", only_b)
    if b + c == 0:
        return 1.0
    return float(min(1.0, 2.0 * stats.binom.cdf(min(b, c), b + c, 0.5)))


def holm(p_values) -> list[float]:
    """Holm-Bonferroni adjusted p-values of one family, in the order given."""
    p = np.asarray(list(p_values), np.float64)
    if p.size == 0:
        return []
    if not np.all((p >= 0) & (p <= 1)):
        raise ValueError(f"p-values must lie in [0, 1], got {p.tolist()}")
    order = np.argsort(p, kind="stable")
    m = p.size
    adjusted = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out.tolist()
