"""The paper's figures drawn from the committed records alone (fdl.evaluate.records).

    curves = latency_curves(summary(found), task)     # summary: fdl.evaluate.report's
        -> {method: {"latency_s": [s...], "success": [rate...], "success_ci": [(lo, hi) | None...],
                     "peak_force_n": [N | None...], "peak_ci": [(lo, hi) | None...],
                     "seeds": [n...]}}
    write_figures(found, directory) -> [path...]   # fig4-<task>.png per task of the latency study
    write_trace_figures(traces, directory) -> [path...]   # fig3-<task>-seed<N>.png per kept trace

Fig. 4 in the paper's form: success and peak force (successful trials) against the added reference
latency, one line per method. A line is the mean over the model seeds recorded at that latency (a
seed's success rate, a seed's mean peak force over its successes); the band spans the lowest to
the highest seed, so it shows how far two trainings of the same config lie apart, not a confidence
interval (those are RESULTS.md's). A point of one model seed has no band.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fdl.evaluate.records import Record
from fdl.evaluate.report import summary
from fdl.evaluate.tables import task_name


def _band(values: list[float]) -> tuple[float, float] | None:
    return (min(values), max(values)) if len(values) > 1 else None


def latency_curves(counts: dict, task: str) -> dict:
    """The latency study's curves of `task` (module doc) from the records' per-seed counts,
    `counts` = fdl.evaluate.report.summary(found) (what `fdl report --json` prints)."""
    curves = {}
    for method, by_ms in counts["latency"].get(task, {}).items():
        curve: dict = {k: [] for k in ("latency_s", "success", "success_ci", "peak_force_n")}
        curve.update(peak_ci=[], seeds=[])
        for ms, cell in sorted(by_ms.items(), key=lambda item: int(item[0])):
            seeds = cell["per_seed"].values()
            rates = [s["successes"] / s["trials"] for s in seeds]
            peaks = [s["peak_force_n"] for s in seeds if s["peak_force_n"] is not None]
            curve["latency_s"].append(int(ms) / 1000.0)
            curve["success"].append(float(np.mean(rates)))
            curve["success_ci"].append(_band(rates))
            curve["peak_force_n"].append(float(np.mean(peaks)) if peaks else None)
            curve["peak_ci"].append(_band(peaks))
            curve["seeds"].append(len(rates))
        curves[method] = curve
    return curves


def write_figures(found: list[Record], directory: str | Path) -> list[Path]:
    """Fig. 4 of every task with latency records, as `directory`/fig4-<task>.png."""
    from fdl.evaluate.plots import plot_latency

    counts = summary(found)
    written = []
    for task in sorted(counts["latency"]):
        curves = latency_curves(counts, task)
        seeds = sorted(
            {
                int(seed)
                for by_ms in counts["latency"][task].values()
                for c in by_ms.values()
                for seed in c["per_seed"]
            }
        )
        title = (
            f"{task_name(task)}: mean over model seeds {', '.join(map(str, seeds))} (band: lowest "
            "to highest seed)"
            if len(seeds) > 1
            else f"{task_name(task)}: model seed {seeds[0]}"
        )
        written.append(plot_latency(curves, Path(directory) / f"fig4-{task}.png", title))
    return written


def write_trace_figures(traces: list[tuple[dict, dict]], directory: str | Path) -> list[Path]:
    """Fig. 3 of every kept trace (fdl.evaluate.trace_record.load's (meta, arrays)), as
    `directory`/fig3-<task>-seed<model seed>.png: the estimated force and the executed correction of
    that trial (fdl.evaluate.plots.plot_trace)."""
    from fdl.evaluate.plots import plot_trace
    from fdl.evaluate.tables import method_name

    written = []
    for meta, arrays in traces:
        path = Path(directory) / f"fig3-{meta['task']}-seed{meta['model_seed']}.png"
        title = (
            f"{method_name(meta['method'])} on {task_name(meta['task'])}, model seed "
            f"{meta['model_seed']}, trial seed {meta['seed']} ({meta['seed_split']}): "
            f"{'success' if meta['success'] else 'failure'}, peak {meta['peak_force_n']:.1f} N"
        )
        plot_trace(arrays, path, title=title)
        written.append(path)
    return written
