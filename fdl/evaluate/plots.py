"""PNG figures (matplotlib, Agg backend): the qualitative contact trace and the
latency-sensitivity curves.

plot_trace(trace, path, title=..., threshold_n=1.0) -> events  (paper Fig. "Button Pressing" trace)
    top: estimated force components f_x, f_y, f_z of arm 0 (N) and the true contact force norm;
    bottom: translational correction magnitude of the executed command (mm: total, force and delay
    parts); vertical lines at contact onset, peak force and contact release
    (fdl.evaluate.metrics.contact_events on the TRUE contact force), the returned events.
plot_latency(curves, path) -> path                             (paper Fig. "latency sensitivity")
    curves = {method: {"latency_s": [...], "success": [...], "success_ci": [(lo, hi)...] | None,
                       "peak_force_n": [...], "peak_ci": [...] | None}}
    left: success rate (%) vs additional latency (ms); right: mean peak force over successful
    trials. ForceDelta-VLA: blue solid line, circles; Temporal Teacher: gray dashed line, squares.
plot_timing(timing, path) -> path                              (the wall-clock runtime, fdl.runtime)
    timing = {"tick_period_ms": (N,), "command_ms": (N,), "reference_latency_ms": (R,),
              "student_latency_ms": (S,), "period_ms": float, "deadline_ms": float}: histograms of
    the tick period (the nominal period marked), of when each command was sent after its state tick
    (the command deadline marked), of the reference and of the student latency; the median marked on
    each.
plot_cache_age(report, path) -> path                           (the latency study's cache ages)
    report = fdl.evaluate.age_report.cache_age_report(...); one row per (method, task) with a
    student: the training histogram, then one per study point (fraction of corrections per BIN_S
    bin), the trained [min, max] marked, each point titled with its share of corrections beyond the
    trained max.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fdl.evaluate.metrics import contact_events  # noqa: E402
from fdl.evaluate.tables import method_name  # noqa: E402

STYLES = {
    "full": {"color": "tab:blue", "linestyle": "-", "marker": "o"},
    "temporal_teacher": {"color": "gray", "linestyle": "--", "marker": "s"},
    "a2c2": {"color": "tab:green", "linestyle": "-.", "marker": "^"},
    "rtc": {"color": "tab:orange", "linestyle": ":", "marker": "v"},
    "rtc_trained": {"color": "tab:red", "linestyle": "-.", "marker": "D"},
}


def plot_trace(
    trace: dict, path: str | Path, title: str = "", threshold_n: float = 1.0, arm: int = 0
) -> dict:
    """Force components and translational correction magnitude over one episode; returns
    the contact events."""
    t = np.asarray(trace["time"], np.float64)
    wrench = np.asarray(trace["wrench"], np.float64)[:, arm]
    true_force = np.linalg.norm(np.asarray(trace["true_wrench"], np.float64)[:, arm, :3], axis=-1)
    events = contact_events(t, true_force, threshold_n)
    fig, (ax_f, ax_c) = plt.subplots(2, 1, figsize=(7.0, 4.8), sharex=True, height_ratios=[3, 2])
    for i, (name, color) in enumerate(
        (("$f_x$", "tab:red"), ("$f_y$", "tab:green"), ("$f_z$", "tab:blue"))
    ):
        ax_f.plot(t, wrench[:, i], color=color, lw=1.0, label=f"{name} (estimated)")
    ax_f.plot(t, true_force, color="black", lw=0.8, ls=":", label="|f| (true contact)")
    ax_f.set_ylabel("force (N)")
    ax_f.legend(loc="upper left", fontsize=7, ncol=2)
    mm = lambda key: 1000.0 * np.asarray(trace[key], np.float64)[:, arm]  # noqa: E731
    total = mm("correction_m")
    if np.isfinite(total).any():
        ax_c.plot(t, total, color="tab:purple", lw=1.2, label="total correction")
        ax_c.plot(
            t, mm("force_correction_m"), color="tab:orange", lw=0.8, label="force part (clipped dF)"
        )
        ax_c.plot(
            t, mm("delay_correction_m"), color="tab:cyan", lw=0.8, label="delay part (clipped dD)"
        )
        ax_c.legend(loc="upper left", fontsize=7, ncol=3)
    else:
        ax_c.text(
            0.5,
            0.5,
            "no student corrections (direct execution or reference only)",
            ha="center",
            va="center",
            transform=ax_c.transAxes,
            fontsize=8,
            color="gray",
        )
    ax_c.set_ylabel("translational\ncorrection (mm)")
    ax_c.set_xlabel("time (s)")
    low, high = ax_f.get_ylim()
    for level, (key, label, color) in enumerate(
        (
            ("onset_s", "contact onset", "tab:green"),
            ("peak_s", "peak force", "tab:red"),
            ("release_s", "contact release", "tab:gray"),
        )
    ):
        if events[key] is not None:
            for ax in (ax_f, ax_c):
                ax.axvline(events[key], color=color, lw=0.9, ls="--")
            ax_f.text(
                events[key],
                high - (0.12 + 0.3 * level) * (high - low),
                f" {label}",
                rotation=90,
                va="top",
                ha="right",
                fontsize=7,
                color=color,
            )
    ax_f.set_title(title, fontsize=9)
    fig.tight_layout()
    path = save(fig, path)
    return events


def _histogram(ax, summary: dict | None, color: str, title: str, trained: dict | None) -> None:
    """One cache-age histogram (fractions per bin) with the trained range marked."""
    counts = np.asarray(summary["histogram"]["counts"] if summary else [], np.float64)
    if counts.sum() > 0:
        edges = np.asarray(summary["histogram"]["edges"], np.float64)
        ax.stairs(counts / counts.sum(), edges, fill=True, color=color, alpha=0.7)
    else:
        ax.text(
            0.5,
            0.5,
            "no ages",
            ha="center",
            va="center",
            transform=ax.transAxes,
            fontsize=8,
            color="gray",
        )
    if trained is not None and trained.get("max") is not None:
        for x in (trained["min"], trained["max"]):
            ax.axvline(x, color="black", lw=0.8, ls="--")
    ax.set_title(title, fontsize=8)
    ax.set_xlabel("cache age t - t_k (s)", fontsize=7)
    ax.tick_params(labelsize=7)


def plot_cache_age(report: dict, path: str | Path) -> Path:
    """Training vs deployed cache ages per study point (see the module doc)."""
    groups = report["groups"]
    n_cols = 1 + max([len(g["points"]) for g in groups], default=0)
    fig, axes = plt.subplots(
        max(len(groups), 1),
        n_cols,
        figsize=(2.4 * n_cols, 2.2 * max(len(groups), 1)),
        sharex=True,
        squeeze=False,
    )
    for row, group in zip(axes, groups, strict=False):
        trained = group["training"]
        name = f"{method_name(group['method'])}, {group['task']}"
        _histogram(
            row[0],
            trained,
            "tab:green",
            f"trained ({name})" if trained else "trained: not recorded",
            trained,
        )
        row[0].set_ylabel("fraction of corrections", fontsize=7)
        for ax, point in zip(row[1:], group["points"], strict=False):
            above = point["fraction"]["above"]
            beyond = "" if above is None else f", {100 * above:.0f} % beyond"
            _histogram(
                ax,
                point["deployed"],
                "tab:blue",
                f"+{1000 * point['additional_latency_s']:.0f} ms{beyond}",
                trained,
            )
    for ax in axes.flat:
        if not ax.has_data() and not ax.texts:
            ax.set_visible(False)
    fig.tight_layout()
    path = save(fig, path)
    return path


def plot_timing(timing: dict, path: str | Path, title: str = "") -> Path:
    """Histograms of the tick period, the command times and both latencies (see the module doc)."""
    panels = (
        ("tick_period_ms", "control tick period (ms)", "tab:blue"),
        ("command_ms", "command sent after its state tick (ms)", "tab:purple"),
        ("reference_latency_ms", "reference latency (ms): query sent -> reply used", "tab:green"),
        ("student_latency_ms", "student latency (ms)", "tab:orange"),
    )
    fig, axes = plt.subplots(1, 4, figsize=(13.0, 3.0))
    for ax, (key, label, color) in zip(axes, panels, strict=True):
        values = np.asarray(timing[key], np.float64)
        values = values[np.isfinite(values)]
        if values.size:
            ax.hist(values, bins=60, color=color, alpha=0.8)
            ax.axvline(
                float(np.median(values)),
                color="black",
                lw=0.8,
                label=f"median {np.median(values):.2f}",
            )
        else:
            ax.text(
                0.5,
                0.5,
                "none",
                ha="center",
                va="center",
                transform=ax.transAxes,
                fontsize=8,
                color="gray",
            )
        ax.set_xlabel(label, fontsize=8)
        ax.set_yscale("log")
        ax.tick_params(labelsize=7)
    axes[0].axvline(
        timing["period_ms"],
        color="tab:gray",
        lw=0.8,
        ls="--",
        label=f"period {timing['period_ms']:g}",
    )
    axes[1].axvline(
        timing["deadline_ms"],
        color="tab:red",
        lw=0.8,
        ls="--",
        label=f"deadline {timing['deadline_ms']:g}",
    )
    axes[0].set_ylabel("ticks / queries", fontsize=8)
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save(fig, path)


def _band(intervals) -> tuple[np.ndarray, np.ndarray]:
    """[(low, high) | None, ...] -> (low (N,), high (N,)) with NaN where an interval is missing."""
    pairs = np.array(
        [(np.nan, np.nan) if ci is None else ci for ci in intervals], np.float64
    ).reshape(-1, 2)
    return pairs[:, 0], pairs[:, 1]


def plot_latency(curves: dict, path: str | Path, title: str = "") -> Path:
    """Success and mean peak force (successful trials) vs additional reference latency,
    one line per method."""
    fig, (ax_s, ax_p) = plt.subplots(1, 2, figsize=(8.0, 3.2))
    for method, c in curves.items():
        style = STYLES.get(method, {"marker": "^", "linestyle": "-."})
        ms = 1000.0 * np.asarray(c["latency_s"], np.float64)
        success = 100.0 * np.asarray(c["success"], np.float64)
        (line,) = ax_s.plot(ms, success, label=method_name(method), **style)
        # the line's own colour (the cycle's where the style names none), for its band and its force
        color = line.get_color()
        if c.get("success_ci"):
            lo, hi = _band(c["success_ci"])
            ax_s.fill_between(ms, 100.0 * lo, 100.0 * hi, color=color, alpha=0.15)
        peak = np.asarray([np.nan if p is None else p for p in c["peak_force_n"]], np.float64)
        ax_p.plot(ms, peak, label=method_name(method), **{**style, "color": color})
        if c.get("peak_ci"):
            lo, hi = _band(c["peak_ci"])
            ax_p.fill_between(ms, lo, hi, color=color, alpha=0.15)
    if not any(p is not None for c in curves.values() for p in c["peak_force_n"]):
        ax_p.text(
            0.5,
            0.5,
            "no successful trials",
            ha="center",
            va="center",
            transform=ax_p.transAxes,
            fontsize=8,
            color="gray",
        )
    ax_p.set_xlim(ax_s.get_xlim())
    ax_s.set_xlabel("additional reference latency (ms)")
    ax_s.set_ylabel("success rate (%)")
    ax_s.set_ylim(-5, 105)
    ax_p.set_xlabel("additional reference latency (ms)")
    ax_p.set_ylabel("peak force, successful trials (N)")
    ax_s.legend(fontsize=6, framealpha=0.6)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = save(fig, path)
    return path


def save(fig, path) -> Path:
    """Write the figure as a PNG at path (its directory created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
