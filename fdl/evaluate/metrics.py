"""Per-trial records and the paper's metrics (Sec. IV): success rate, peak contact
force, completion time.

    trial = TrialResult(method, task, env_variant, n_arms, seed, trial, additional_latency_s,
        success, ...)
    summarize(trials) -> {"n", "successes", "success_rate", "peak_force_n": {mean, std, n},
                          "completion_s": {...}, "peak_true_force_n": {...},
                          "student_wrench_input_max_n", "teacher_wrench_input_max_n", ...}
    by_key(trials, "method", "task") -> {(method, task): [trials]}
    contact_events(time, force_n, threshold_n) -> {"onset_s", "peak_s", "peak_n", "release_s"}

Conventions of the paper: the success rate is over all trials; peak contact force (the episode's
peak norm of the robot's estimated contact force low-pass filtered like a real robot's,
sim.wrench.ContactForceLowPass, N, max over arms) and completion time (s, when the final held
success began) are means (and standard deviations) over the SUCCESSFUL trials only.
peak_true_force_n is the same peak of the simulator's TRUE contact force (solver impact transients
included), reported beside it. The input audit (student_/teacher_wrench_input_max_n: the largest
physical wrench component a network received, N and N*m; None where it received none) is a maximum
over trials; corrections_beyond_range and stale_reference_ticks (student corrections older than the
student's trained cache ages, and the ticks deploy.stale_reference replaced them) are sums over
trials. Pooled values (a platform, "across tasks") pool the trials of the tasks; the "Avg." of
Table II is the mean of the per-task success rates.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields

import numpy as np

ROW_FIELDS = (
    "study",
    "method",
    "task",
    "env_variant",
    "n_arms",
    "seed",
    "trial",
    "additional_latency_s",
    "success",
    "failed",
    "completion_s",
    "peak_force_n",
    "duration_s",
    "safety_stop",
    "reference_queries",
    "student_queries",
    "student_fraction",
    "wall_s",
    "peak_true_force_n",
    "student_wrench_input_max_n",
    "teacher_wrench_input_max_n",
    "corrections_beyond_range",
    "stale_reference_ticks",
    "trace_path",
    "video_path",
)


@dataclass
class TrialResult:
    """One evaluated trial; `trace` / `frames` (optional, not part of the row) from
    fdl.deploy.loop.run_episode."""

    method: str
    task: str
    env_variant: str
    n_arms: int
    seed: int
    trial: int  # index of the seed within its task (paired across methods)
    additional_latency_s: float
    success: bool
    failed: bool
    completion_s: float | None
    peak_force_n: float
    duration_s: float
    reference_queries: int
    student_queries: int
    student_fraction: float
    wall_s: float
    safety_stop: bool = False  # the simulator's safety reflex stopped the arm (a failed trial)
    study: str = "main"  # main | latency
    # relative to the directory of the trials.json that lists the trial
    trace_path: str | None = None
    video_path: str | None = None
    peak_true_force_n: float = math.nan  # peak of the true contact force norm (N)
    # largest physical wrench component the student received
    student_wrench_input_max_n: float | None = None
    # the same for the teacher (None: it received no wrench)
    teacher_wrench_input_max_n: float | None = None
    # ticks a student correction older than its trained cache ages commanded
    corrections_beyond_range: int = 0
    # ticks deploy.stale_reference replaced such a correction (reference_alone, hold)
    stale_reference_ticks: int = 0
    # (ticks a student commanded,) s: t_s - t_k
    cache_ages: np.ndarray | None = field(default=None, repr=False)
    trace: dict | None = field(default=None, repr=False)
    frames: list | None = field(default=None, repr=False)

    def row(self) -> dict:
        """The scalar fields in ROW_FIELDS order (JSON / CSV)."""
        return {k: getattr(self, k) for k in ROW_FIELDS}

    @classmethod
    def from_row(cls, row: dict) -> TrialResult:
        known = {f.name for f in fields(cls)} - {"trace", "frames", "cache_ages"}
        return cls(**{k: v for k, v in row.items() if k in known})


def by_key(trials: Iterable[TrialResult], *keys: str) -> dict[tuple, list[TrialResult]]:
    """Trials grouped by the given attributes, in first-seen order."""
    out: dict[tuple, list[TrialResult]] = {}
    for t in trials:
        out.setdefault(tuple(getattr(t, k) for k in keys), []).append(t)
    return out


def _moments(values: list[float]) -> dict:
    if not values:
        return {"mean": None, "std": None, "n": 0}
    a = np.asarray(values, np.float64)
    return {
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "n": int(a.size),
    }


def input_max(trials: Iterable[TrialResult], network: str) -> float | None:
    """The largest `<network>_wrench_input_max_n` (student | teacher) over the trials; None where
    none got a wrench."""
    values = [v for t in trials if (v := getattr(t, f"{network}_wrench_input_max_n")) is not None]
    return max(values) if values else None


def summarize(trials: list[TrialResult]) -> dict:
    """Success rate over all trials; peak forces and completion time (mean, std, n) over
    the successful ones.

    Also the peak force over all trials (`peak_force_all_n`), a diagnostic that does not condition
    on success, the input audit over all trials (input_max), the number of trials the simulator's
    safety reflex stopped (`safety_stops`) and the stale-reference counts summed over trials.
    """
    ok = [t for t in trials if t.success]
    return {
        "n": len(trials),
        "successes": len(ok),
        "success_rate": len(ok) / len(trials) if trials else None,
        "peak_force_n": _moments([t.peak_force_n for t in ok]),
        "completion_s": _moments([t.completion_s for t in ok]),
        "peak_force_all_n": _moments([t.peak_force_n for t in trials]),
        "peak_true_force_n": _moments([t.peak_true_force_n for t in ok]),
        "student_wrench_input_max_n": input_max(trials, "student"),
        "teacher_wrench_input_max_n": input_max(trials, "teacher"),
        "safety_stops": sum(bool(t.safety_stop) for t in trials),
        "corrections_beyond_range": sum(int(t.corrections_beyond_range) for t in trials),
        "stale_reference_ticks": sum(int(t.stale_reference_ticks) for t in trials),
    }


def task_average(trials: list[TrialResult]) -> float | None:
    """Mean over tasks of the per-task success rates (Table II's Avg.)."""
    rates = [summarize(group)["success_rate"] for group in by_key(trials, "task").values()]
    return float(np.mean(rates)) if rates else None


def platform(n_arms: int) -> str:
    return "single" if int(n_arms) == 1 else "bimanual"


def contact_events(
    time: np.ndarray, force_n: np.ndarray, threshold_n: float, min_gap_s: float = 0.1
) -> dict:
    """Contact onset, peak force and contact release of one episode (time (N,) s,
    contact force norm (N,) N).

    onset: the first time the force exceeds the threshold; peak: its argmax; release: the first time
    at or after the peak from which the force stays at or below the threshold for at least
    `min_gap_s` (or until the episode ends), so the chatter of a sliding or jammed contact is not a
    release; None if contact persists. All None (peak_n the maximum) without contact.
    """
    time, force_n = np.asarray(time, np.float64), np.asarray(force_n, np.float64)
    if time.shape != force_n.shape or time.ndim != 1:
        raise ValueError(f"time and force must be (N,) alike, got {time.shape} and {force_n.shape}")
    above = force_n > threshold_n
    if not above.any():
        return {
            "onset_s": None,
            "peak_s": None,
            "peak_n": float(force_n.max()) if force_n.size else None,
            "release_s": None,
        }
    onset, peak = int(np.argmax(above)), int(np.argmax(force_n))
    release = None
    later = np.flatnonzero(above[peak:]) + peak  # contact ticks from the peak on
    for i in np.flatnonzero(~above[peak:]) + peak:
        nxt = later[later > i]
        if nxt.size == 0 or time[nxt[0]] - time[i] >= min_gap_s - 1e-9:
            release = float(time[i])
            break
    return {
        "onset_s": float(time[onset]),
        "peak_s": float(time[peak]),
        "peak_n": float(force_n[peak]),
        "release_s": release,
    }
