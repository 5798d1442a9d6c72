"""Where each evaluated trial's peak contact force happens, and why: a breakdown
from per-tick traces.

    report = analyze(eval_dir)      # trials.json + traces/*.npz of an `fdl eval ... --traces N` run
    cause, facts = classify(trace)        # one trace (fdl.deploy.trace's arrays)

The peak is the tick of the largest TRUE contact force (norm, max over arms): the signal damage
limits use. At that tick the trace tells how the force arose; the first rule that
holds names the cause:

  impact            the force rose from below the contact threshold to the peak within IMPACT_S: a
                    collision transient at contact onset (or re-contact), faster than
                    the controller reacts
  reference_switch  the command jumped by more than JUMP_MM within SWITCH_S before the peak, at a
                    tick where a new reference (or a new chunk of a direct baseline) took over
  correction_push   a student result commanded the peak tick, and its translational correction
                    exceeds CORRECTION_MM: the correction composed onto the reference
                    pushes into the contact
  jam               the force stayed above half the peak for at least JAM_S while the TCP moved
                    slower than JAM_SPEED: the tool is stuck (e.g. the plug on the rim) and the
                    command keeps pressing
  pressing          otherwise: a force built up over time by a command held
                    below the contact surface

`facts` also holds the commanded spring force at the peak, K |p_cmd - p_tcp| (the controller's
translational stiffness; capped at its max force), which separates a force the policy commanded
(about equal) from a transient the controller did not command (peak far above it), and the approach
speed: the TCP's mean speed over the APPROACH_S before the peak, the speed at which an impact hits.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

IMPACT_S = 0.05
SWITCH_S = 0.05
JUMP_MM = 2.0
CORRECTION_MM = 2.0
JAM_S = 0.5
JAM_SPEED = 0.005  # m/s
APPROACH_S = 0.05
CAUSES = ("impact", "reference_switch", "correction_push", "jam", "pressing")


def _norm_max(x: np.ndarray) -> np.ndarray:
    """(N, A, 3+) -> (N,) the largest per-arm norm of the first three components."""
    return np.linalg.norm(np.asarray(x, np.float64)[..., :3], axis=-1).max(axis=-1)


def _with_final_tick(trace: dict, final_peak_n: float) -> dict:
    """The trace plus the observation that ended the episode (a trace row is taken before each step,
    so the tick whose force damaged the object is not in it): its true force is the trial's peak,
    its state the last."""
    out = {
        k: np.concatenate([np.asarray(v), np.asarray(v)[-1:]])
        for k, v in trace.items()
        if k != "true_wrench"
    }
    out["time"][-1] += float(np.median(np.diff(trace["time"]))) if len(trace["time"]) > 1 else 0.01
    final = np.zeros_like(np.asarray(trace["true_wrench"])[-1:])
    final[0, 0, 2] = final_peak_n
    out["true_wrench"] = np.concatenate([np.asarray(trace["true_wrench"]), final])
    return out


def classify(
    trace: dict,
    contact_threshold_n: float = 1.0,
    stiffness_n_per_m: float = 800.0,
    max_force_n: float = 60.0,
    final_peak_n: float | None = None,
) -> tuple[str, dict]:
    """(cause in CAUSES, facts) for one trace: time (N,), true_wrench (N, A, 6),
    tcp_pos / command_pos (N, A, 3), source (N,), reference_id (N,), correction_m (N, A).
    `final_peak_n`: the trial's peak true force; when the trace does not reach it, the peak is the
    tick that ended the episode (see _with_final_tick)."""
    if final_peak_n is not None and final_peak_n > _norm_max(trace["true_wrench"]).max() + 1e-9:
        trace = _with_final_tick(trace, final_peak_n)
    time = np.asarray(trace["time"], np.float64)
    force = _norm_max(trace["true_wrench"])
    peak = int(np.argmax(force))
    dt = float(np.median(np.diff(time))) if time.size > 1 else 0.01
    below = np.flatnonzero(force[: peak + 1] <= contact_threshold_n)
    rise_s = (peak - below[-1]) * dt if below.size else peak * dt
    command = np.asarray(trace["command_pos"], np.float64)
    tcp = np.asarray(trace["tcp_pos"], np.float64)
    spring = min(
        max_force_n,
        stiffness_n_per_m * float(np.linalg.norm(command[peak] - tcp[peak], axis=-1).max()),
    )
    window = slice(max(0, peak - int(round(SWITCH_S / dt))), peak + 1)
    jumps = (
        np.linalg.norm(np.diff(command[: peak + 1], axis=0), axis=-1).max(axis=-1)
        if peak
        else np.zeros(0)
    )
    refs = np.asarray(trace["reference_id"])
    switched = np.flatnonzero(refs[1 : peak + 1] != refs[:peak]) + 1
    switch_jump_mm = max(
        (1000 * jumps[i - 1] for i in switched if window.start <= i <= peak), default=0.0
    )
    correction = np.asarray(trace["correction_m"], np.float64)[peak]
    correction_mm = float(np.nanmax(correction)) * 1000 if np.isfinite(correction).any() else 0.0
    high = force >= 0.5 * force[peak]
    start, end = peak, peak
    while start > 0 and high[start - 1]:
        start -= 1
    while end + 1 < force.size and high[end + 1]:
        end += 1
    speed = (
        np.linalg.norm(np.diff(tcp[start : end + 1], axis=0), axis=-1).max(axis=-1) / dt
        if end > start
        else [0.0]
    )
    high_s = (end - start + 1) * dt
    source = int(np.asarray(trace["source"])[peak])
    before = max(0, peak - int(round(APPROACH_S / dt)))
    approach = (
        float(np.linalg.norm(tcp[peak] - tcp[before], axis=-1).max() / ((peak - before) * dt))
        if peak
        else 0.0
    )
    facts = {
        "approach_speed_m_s": approach,
        "peak_n": float(force[peak]),
        "peak_s": float(time[peak]),
        "rise_s": float(rise_s),
        "commanded_spring_n": spring,
        "switch_jump_mm": float(switch_jump_mm),
        "correction_mm": correction_mm,
        "above_half_peak_s": float(high_s),
        "median_speed_above_half_peak_m_s": float(np.median(speed)),
        "source": source,
    }
    if rise_s <= IMPACT_S:
        return "impact", facts
    if switch_jump_mm > JUMP_MM:
        return "reference_switch", facts
    if source == 2 and correction_mm > CORRECTION_MM:
        return "correction_push", facts
    if high_s >= JAM_S and float(np.median(speed)) < JAM_SPEED:
        return "jam", facts
    return "pressing", facts


def demonstration_trace(episode) -> dict:
    """The classify() inputs of a recorded sim.dataset episode (the expert's
    commands; no references)."""
    n = len(episode["proprio/time"])
    return {
        "time": episode["proprio/time"],
        "true_wrench": episode["wrench/true"],
        "tcp_pos": episode["proprio/tcp_pos"],
        "command_pos": episode["action/pos"],
        "source": np.ones(n, int),
        "reference_id": np.zeros(n, int),
        "correction_m": np.full((n, episode.n_arms), np.nan),
    }


def _add(methods: dict, method: str, row: dict, trace: dict, contact_threshold_n: float) -> None:
    cause, facts = classify(trace, contact_threshold_n, final_peak_n=row.get("peak_true_force_n"))
    m = methods.setdefault(method, {"all": Counter(), "success": Counter(), "trials": []})
    m["all"][cause] += 1
    if row["success"]:
        m["success"][cause] += 1
    m["trials"].append(
        {
            "seed": row["seed"],
            "task": row["task"],
            "success": row["success"],
            "cause": cause,
            **facts,
        }
    )


def analyze(
    eval_dir: str | Path, dataset: str | Path | None = None, contact_threshold_n: float = 1.0
) -> dict:
    """Per method (and "expert", the demonstrations of `dataset`): cause counts over all traced
    trials and over the successful ones, per-trial facts, and the means over successes."""
    eval_dir = Path(eval_dir)
    listing = eval_dir / "trials.json"
    if not listing.is_file():
        raise FileNotFoundError(
            f"{listing} does not exist: point at the output directory of an `fdl eval` run"
        )
    rows = json.loads(listing.read_text())["trials"]
    traced = [r for r in rows if r.get("trace_path")]
    if not traced:
        raise ValueError(
            f"no trial in {listing} has a trace: rerun fdl eval with --traces N (N = --trials "
            "for all)"
        )
    methods: dict[str, dict] = {}
    for row in traced:
        with np.load(eval_dir / row["trace_path"]) as data:
            _add(methods, row["method"], row, {k: data[k] for k in data.files}, contact_threshold_n)
    if dataset is not None:
        from sim.dataset import Dataset

        demos = Dataset(dataset)
        for i in range(len(demos)):
            episode = demos.load(i, images=False)
            row = {
                "seed": int(episode.seed),
                "task": episode.task,
                "success": bool(episode.success),
            }
            _add(methods, "expert", row, demonstration_trace(episode), contact_threshold_n)
    success_mean = lambda v, key: _mean([t[key] for t in v["trials"] if t["success"]])  # noqa: E731
    return {
        "eval_dir": str(eval_dir),
        "dataset": None if dataset is None else str(dataset),
        "causes": list(CAUSES),
        "methods": {
            k: {
                "all": dict(v["all"]),
                "success": dict(v["success"]),
                "trials": v["trials"],
                "mean_peak_success_n": success_mean(v, "peak_n"),
                "mean_commanded_spring_success_n": success_mean(v, "commanded_spring_n"),
                "mean_approach_speed_success_m_s": success_mean(v, "approach_speed_m_s"),
            }
            for k, v in methods.items()
        },
    }


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def markdown_table(report: dict) -> str:
    """Cause counts per method (successful trials / all traced trials) and the mean peak
    of the successes."""
    head = (
        "| method | "
        + " | ".join(report["causes"])
        + " | mean peak, successes (N) | commanded spring (N) | approach speed (mm/s) |"
    )
    lines = [head, "|" + "---|" * (len(report["causes"]) + 4)]
    fmt = lambda x, scale=1.0: "-" if x is None else f"{scale * x:.1f}"  # noqa: E731
    for method, m in report["methods"].items():
        cells = [f"{m['success'].get(c, 0)} / {m['all'].get(c, 0)}" for c in report["causes"]]
        lines.append(
            f"| {method} | " + " | ".join(cells) + f" | {fmt(m['mean_peak_success_n'])} | "
            f"{fmt(m['mean_commanded_spring_success_n'])} | "
            f"{fmt(m['mean_approach_speed_success_m_s'], 1000)} |"
        )
    return "\n".join(lines)
