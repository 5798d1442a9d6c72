"""Confidence intervals (default 95%) of evaluation metrics: exact for success rates, else seeded
percentile bootstraps over episodes (2000 resamples); corrected paired success comparisons.

    bootstrap_ci(values, mask=None, n_boot=2000, confidence=0.95, seed=0) -> Interval | None
    stratified_ci([values per task], [mask per task], ...) -> Interval | None  (mean across tasks)
    paired_difference_ci(a, b, ...) -> Interval | None                  (mean of a - b, paired)
    model_seed_ci([[values per task] per model seed], ...) -> Interval  (two-stage: seeds, episodes)
    rate_interval(successes (n,) bool, confidence) -> Interval          (Clopper-Pearson)
    success_across_tasks([successes per task], ...) -> Interval         (the mean of the task rates)
    method_statistics(trials, n_boot, confidence, seed)
        -> {method: {"tasks": {task: {metric: Interval}}, "mean": {metric: Interval}}}
    paired_success_differences(trials, reference, ...) -> {method: {task: comparison}}
        (Newcombe, McNemar, Holm)
    paired_peak_force_differences(trials, reference, ...) -> {method: {task: comparison}}
        (both succeed; Holm)
    correct_family([comparison, ...], confidence)   Holm over a family of several calls' comparisons

Success rates (fdl.evaluate.proportions, which says why): a task's rate has the exact
Clopper-Pearson interval, wide at 0/n and n/n; the mean across tasks of a paired design (every task
the same number of trials) is the pooled rate with its exact interval, and falls back to the
stratified bootstrap where task sizes differ.

Resampling unit: the episode. A conditional metric (peak force or completion time over the
SUCCESSFUL trials) resamples all episodes and averages it over each resample's successful ones
(`mask`), so the interval also reflects how many trials succeed; resamples without any success are
left out. The mean across tasks resamples every task's episodes independently (stratified) and
averages the per-task statistics (tasks without a success are left out of a conditional mean). The
seed fixes the resample indices: with paired seeds (the same trials in the same order for every
method) every method is resampled identically, so different methods' intervals are paired.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass

import numpy as np

from fdl.evaluate import proportions
from fdl.evaluate.metrics import TrialResult, by_key

METRICS = ("success_rate", "peak_force_n", "completion_s", "peak_true_force_n")


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap interval [low, high] and the number of
    episodes behind it."""

    estimate: float
    low: float
    high: float
    n: int
    confidence: float

    def as_dict(self) -> dict:
        return asdict(self)

    def contains(self, x: float) -> bool:
        return self.low <= x <= self.high


def _check(n_boot: int, confidence: float) -> None:
    if int(n_boot) < 1:
        raise ValueError(f"bootstrap samples must be >= 1, got {n_boot}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def _resampled_means(
    values: np.ndarray, mask: np.ndarray, rng: np.random.Generator, n_boot: int
) -> np.ndarray:
    """(n_boot,) masked means of episode resamples (NaN where a resample holds
    no masked episode)."""
    n = values.size
    idx = rng.integers(0, n, size=(n_boot, n))
    w = mask[idx].astype(np.float64)
    total = (np.where(mask, values, 0.0)[idx] * w).sum(1)
    count = w.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _interval(estimate: float, stats: np.ndarray, n: int, confidence: float) -> Interval:
    stats = stats[np.isfinite(stats)]
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha]) if stats.size else (estimate, estimate)
    return Interval(float(estimate), float(low), float(high), int(n), float(confidence))


def _prepare(values, mask) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(values, np.float64).reshape(-1)
    m = np.ones(v.shape, bool) if mask is None else np.asarray(mask, bool).reshape(-1)
    if m.shape != v.shape:
        raise ValueError(f"mask must match the values: {m.shape} vs {v.shape}")
    if not np.all(np.isfinite(v[m])):
        raise ValueError("bootstrap values contain NaN or inf")
    return v, m


def bootstrap_ci(
    values, mask=None, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval | None:
    """Interval of the mean of values[mask] over episode resamples; None if no
    episode is masked in."""
    _check(n_boot, confidence)
    v, m = _prepare(values, mask)
    if not m.any():
        return None
    rng = np.random.default_rng(seed)
    return _interval(
        float(v[m].mean()), _resampled_means(v, m, rng, n_boot), int(m.sum()), confidence
    )


def stratified_ci(
    groups, masks=None, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval | None:
    """Interval of the mean over groups (tasks) of the per-group masked means; groups
    resampled independently."""
    _check(n_boot, confidence)
    masks = [None] * len(groups) if masks is None else masks
    prepared = [_prepare(v, m) for v, m in zip(groups, masks, strict=True)]
    prepared = [(v, m) for v, m in prepared if m.any()]
    if not prepared:
        return None
    rng = np.random.default_rng(seed)
    per_group = np.stack([_resampled_means(v, m, rng, n_boot) for v, m in prepared])  # (G, n_boot)
    with warnings.catch_warnings():
        # a resample in which no group has a masked episode
        warnings.simplefilter("ignore", RuntimeWarning)
        stats = np.nanmean(per_group, axis=0)
    estimate = float(np.mean([v[m].mean() for v, m in prepared]))
    return _interval(estimate, stats, int(sum(m.sum() for _, m in prepared)), confidence)


def rate_interval(successes, confidence: float = 0.95) -> Interval:
    """The rate of a (n,) bool array of outcomes with its exact interval."""
    outcomes = np.asarray(successes, bool).reshape(-1)
    k, n = int(outcomes.sum()), int(outcomes.size)
    low, high = proportions.clopper_pearson(k, n, confidence)
    return Interval(k / n, low, high, n, float(confidence))


def paired_difference_ci(
    a, b, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval | None:
    """Interval of mean(a - b) over paired episodes (the same seeds, in the same order)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have the same shape, got {a.shape} and {b.shape}")
    return bootstrap_ci(a - b, None, n_boot, confidence, seed)


def model_seed_ci(
    seeds: list[list], n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval:
    """Interval of the mean over model seeds of the mean over tasks of each task's mean, by a
    two-stage bootstrap: each resample draws the model seeds with replacement, then every drawn
    seed's episodes within each task (anew for each draw), so the interval holds the model-to-model
    variance as well as the trial-to-trial one. `seeds`: per model seed, its per-task arrays of
    values (e.g. 0/1 success, or paired differences), the same tasks for every seed."""
    _check(n_boot, confidence)
    if len(seeds) < 2 or len({len(tasks) for tasks in seeds}) != 1 or not seeds[0]:
        raise ValueError("a model-seed interval needs two or more seeds with the same tasks")
    prepared = [[_prepare(v, None)[0] for v in tasks] for tasks in seeds]
    if any(v.size == 0 for tasks in prepared for v in tasks):
        raise ValueError("a model seed has a task without trials")
    rng = np.random.default_rng(seed)
    n_seeds = len(prepared)
    draws = rng.integers(0, n_seeds, size=(n_boot, n_seeds))
    stats = np.zeros(n_boot)
    for d in range(
        n_seeds
    ):  # draw d: every seed resampled independently, then the drawn one picked per resample
        every = np.stack(
            [
                np.mean(
                    [_resampled_means(v, np.ones(v.size, bool), rng, n_boot) for v in tasks], axis=0
                )
                for tasks in prepared
            ]
        )  # (seeds, n_boot)
        stats += every[draws[:, d], np.arange(n_boot)]
    estimate = float(np.mean([np.mean([v.mean() for v in tasks]) for tasks in prepared]))
    return _interval(
        estimate, stats / n_seeds, int(sum(v.size for tasks in prepared for v in tasks)), confidence
    )


def success_across_tasks(
    per_task, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval:
    """The mean over tasks of their success rates (per_task: (n_task,) outcome arrays): with every
    task the same size (the paired design) the pooled rate with its exact interval, else the
    stratified bootstrap."""
    if len({np.size(a) for a in per_task}) == 1:
        return rate_interval(np.concatenate([np.asarray(a, bool) for a in per_task]), confidence)
    return stratified_ci(
        [np.asarray(a, np.float64) for a in per_task], None, n_boot, confidence, seed
    )


def _metric_arrays(trials: list[TrialResult], metric: str) -> tuple[np.ndarray, np.ndarray]:
    success = np.array([t.success for t in trials], bool)
    if metric == "success_rate":
        return success.astype(np.float64), np.ones(len(trials), bool)
    if metric in ("peak_force_n", "peak_true_force_n"):
        return np.array([getattr(t, metric) for t in trials], np.float64), success
    if metric == "completion_s":
        return np.array([t.completion_s if t.success else 0.0 for t in trials], np.float64), success
    raise KeyError(f"unknown metric {metric!r}; choose from {METRICS}")


def method_statistics(
    trials: list[TrialResult], n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """Per method: per task and mean-across-tasks intervals of every metric (None where undefined).

    Trials are ordered by (task, trial index) before resampling, so paired methods
    resample identically.
    """
    out: dict = {}
    for (method,), group in by_key(trials, "method").items():
        tasks = by_key(sorted(group, key=lambda t: (t.task, t.trial)), "task")
        entry = {"tasks": {}, "mean": {}}
        for (task,), rows in tasks.items():
            entry["tasks"][task] = {}
            for metric in METRICS:
                values, mask = _metric_arrays(rows, metric)
                ci = (
                    rate_interval(values, confidence)
                    if metric == "success_rate"
                    else bootstrap_ci(values, mask, n_boot, confidence, seed)
                )
                entry["tasks"][task][metric] = None if ci is None else ci.as_dict()
        for metric in METRICS:
            arrays = [_metric_arrays(rows, metric) for rows in tasks.values()]
            if metric == "success_rate":
                ci = success_across_tasks([a for a, _ in arrays], n_boot, confidence, seed)
            else:
                ci = stratified_ci(
                    [a for a, _ in arrays], [m for _, m in arrays], n_boot, confidence, seed
                )
            entry["mean"][metric] = None if ci is None else ci.as_dict()
        out[method] = entry
    return out


def _against(trials: list[TrialResult], reference: str):
    """(method, task, its trials, the reference's trials on that task) for every
    method != reference."""
    groups = by_key(trials, "method", "task")
    for (method, task), rows in groups.items():
        base = groups.get((reference, task))
        if method != reference and base is not None:
            yield method, task, rows, base


def paired_success_differences(
    trials: list[TrialResult],
    reference: str,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Per method != reference and task: success(method) - success(reference) over the paired seeds.

    Each comparison: estimate, low and high (Newcombe's paired interval), n (pairs), the discordant
    counts (only_method, only_reference), p (McNemar's exact test), p_holm (Holm-adjusted over every
    comparison of the returned family), firm (the interval excludes 0) and firm_holm (p_holm < 1 -
    confidence), and `unpaired`: the seeds either method ran without the other (counted, never
    dropped silently). A method or task without any pair with the reference is a ValueError. n_boot
    and seed are accepted for the signature of the bootstrap statistics and not used: the
    comparison is exact."""
    out: dict = {}
    for method, task, rows, base in _against(trials, reference):
        mine = {t.seed: bool(t.success) for t in rows}
        theirs = {t.seed: bool(t.success) for t in base}
        seeds = sorted(set(mine) & set(theirs))
        if not seeds:
            raise ValueError(
                f"{method} and {reference} share no seed on {task}: a paired comparison needs the "
                "same trials (evaluate both with the same deploy.seed_base and trials)"
            )
        a, b = np.array([mine[s] for s in seeds]), np.array([theirs[s] for s in seeds])
        both, only_a, only_b = int((a & b).sum()), int((a & ~b).sum()), int((~a & b).sum())
        low, high = proportions.newcombe_paired(
            both, only_a, only_b, len(seeds) - both - only_a - only_b, confidence
        )
        out.setdefault(method, {})[task] = {
            "estimate": float(a.mean() - b.mean()),
            "low": low,
            "high": high,
            "n": len(seeds),
            "confidence": float(confidence),
            "only_method": only_a,
            "only_reference": only_b,
            "p": proportions.mcnemar_p(only_a, only_b),
            "firm": not low <= 0.0 <= high,
            "unpaired": len(set(mine) ^ set(theirs)),
        }
    _correct(out, confidence)
    return out


def _correct(comparisons: dict, confidence: float) -> None:
    """Holm-adjust the p of every comparison of one family ({method: {task:
    comparison}}) in place."""
    correct_family(
        [entry for per_task in comparisons.values() for entry in per_task.values()], confidence
    )


def correct_family(family: list[dict], confidence: float) -> None:
    """Set p_holm (Holm-adjusted over the list) and firm_holm (p_holm < 1 - confidence) on
    every comparison."""
    for entry, adjusted in zip(family, proportions.holm([e["p"] for e in family]), strict=True):
        entry["p_holm"], entry["firm_holm"] = adjusted, adjusted < 1.0 - confidence


def paired_peak_force_differences(
    trials: list[TrialResult],
    reference: str,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Per method != reference and task: peak force (N, filtered estimate) of method minus reference
    over the seeds both succeed in: estimate, low, high (a bootstrap of the paired differences), n
    (such pairs), p (Wilcoxon's signed-rank test, exact at these sizes; 1.0 where every difference
    is 0), p_holm and firm_holm over the family, and `unpaired`: seeds where only one of the two
    succeeded or ran. A comparison without any seed both succeed in is left out of the family and
    listed with n = 0."""
    from scipy.stats import wilcoxon

    out: dict = {}
    for method, task, rows, base in _against(trials, reference):
        mine = {t.seed: t.peak_force_n for t in rows if t.success}
        theirs = {t.seed: t.peak_force_n for t in base if t.success}
        seeds = sorted(set(mine) & set(theirs))
        everyone = {t.seed for t in rows} | {t.seed for t in base}
        entry = {
            "n": len(seeds),
            "unpaired": len(everyone) - len(seeds),
            "confidence": float(confidence),
        }
        if seeds:
            ours, ref = np.array([mine[s] for s in seeds]), np.array([theirs[s] for s in seeds])
            ci = paired_difference_ci(ours, ref, n_boot, confidence, seed)
            p = 1.0 if not np.any(ours - ref) else float(wilcoxon(ours - ref).pvalue)
            entry |= {"estimate": ci.estimate, "low": ci.low, "high": ci.high, "p": p}
        out.setdefault(method, {})[task] = entry
    _correct({m: {t: e for t, e in per.items() if e["n"]} for m, per in out.items()}, confidence)
    return out
