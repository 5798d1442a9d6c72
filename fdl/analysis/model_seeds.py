"""Evaluations of several model seeds side by side and pooled
(`fdl analyze model-seeds --eval DIR DIR ...`).

Each DIR is the output of one `fdl eval` / `fdl study latency` run (its trials.json) for one chain
of models (run.seed = N names it `...-seedN`, fdl.runs.model_suffix); every run must use the same
trials, methods and latencies. Per method and additional latency the report gives each seed's
success rate, the spread between seeds, and the pooled rate with a two-stage bootstrap interval
(statistics.model_seed_ci: model seeds resampled, then trials within each), so the interval holds
how much the models themselves vary as well as the trials; with two seeds it is wide by design. The
paired difference of every method against a reference method (the Temporal Teacher when present) is
pooled the same way (trials are paired within a seed: the same environment seeds for every method);
a method whose trials do not pair with the reference's is an error, not a blank.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib
import numpy as np

from fdl.evaluate import statistics
from fdl.evaluate.metrics import TrialResult, by_key
from fdl.evaluate.plots import STYLES, save
from fdl.evaluate.tables import markdown, method_name, percent

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

REFERENCE = "temporal_teacher"


def load(dirs: list[str | Path], labels: list[str] | None = None) -> dict[str, list[TrialResult]]:
    """{label (default: the directory's name): its trials}; a clear error for a directory
    without trials.json."""
    if labels is not None and len(labels) != len(dirs):
        raise ValueError(
            f"{len(labels)} labels for {len(dirs)} directories: give one label per directory"
        )
    runs: dict[str, list[TrialResult]] = {}
    for d, label in zip(map(Path, dirs), labels or [Path(d).name for d in dirs], strict=True):
        path = d / "trials.json"
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist: pass the output directories of `fdl eval` or "
                "`fdl study latency` runs"
            )
        try:
            rows = json.loads(path.read_text())["trials"]
        except (json.JSONDecodeError, KeyError) as err:
            raise ValueError(
                f"{path} is not an evaluation's trials.json ({err}): rerun that evaluation"
            ) from err
        if label in runs:
            raise ValueError(
                f"two directories are labelled {label!r}: pass each model seed's directory once"
            )
        runs[label] = [TrialResult.from_row(r) for r in rows]
    if len(runs) < 2:
        raise ValueError("pass at least two evaluation directories (one per model seed)")
    return runs


def _arrays(trials: list[TrialResult]) -> list[np.ndarray]:
    """Success (0/1) per task, trials in trial order: [(n_task,), ...]."""
    return [
        np.array([t.success for t in sorted(g, key=lambda t: t.trial)], float)
        for _, g in sorted(by_key(trials, "task").items())
    ]


def compare(
    runs: dict[str, list[TrialResult]], n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """{method: {latency_s, seeds: {label: [success]}, pooled, pooled_ci, spread, difference,
    difference_ci, n}}."""
    labels = list(runs)
    keyed = {
        label: by_key(trials, "method", "additional_latency_s") for label, trials in runs.items()
    }
    cells = set.intersection(*(set(k) for k in keyed.values()))
    if not cells:
        raise ValueError(
            f"the evaluations {labels} share no (method, latency): compare runs of the same study"
        )
    methods = sorted({m for m, _ in cells}, key=lambda m: (m != "full", m))
    reference = REFERENCE if REFERENCE in methods else None
    report: dict = {}
    for method in methods:
        c = {
            "latency_s": [],
            "seeds": {label: [] for label in labels},
            "pooled": [],
            "pooled_ci": [],
            "spread": [],
            "difference": [],
            "difference_ci": [],
            "n": [],
        }
        for lat in sorted(lat for m, lat in cells if m == method):
            per_seed = [_arrays(keyed[label][(method, lat)]) for label in labels]
            for label, tasks in zip(labels, per_seed, strict=True):
                c["seeds"][label].append(float(np.mean(np.concatenate(tasks))))
            ci = statistics.model_seed_ci(per_seed, n_boot, confidence, seed)
            rates = [c["seeds"][label][-1] for label in labels]
            c["latency_s"].append(lat)
            c["pooled"].append(ci.estimate)
            c["pooled_ci"].append((ci.low, ci.high))
            c["spread"].append(max(rates) - min(rates))
            c["n"].append(int(sum(len(a) for tasks in per_seed for a in tasks)))
            diff = None
            if reference and method != reference and (reference, lat) in cells:
                theirs = [_arrays(keyed[label][(reference, lat)]) for label in labels]
                if [[a.shape for a in t] for t in per_seed] != [
                    [a.shape for a in t] for t in theirs
                ]:
                    raise ValueError(
                        f"{method} and {reference} at +{1000 * lat:.0f} ms ran different trials: "
                        "evaluate every method on the same trials to compare them"
                    )
                differences = [
                    [a - b for a, b in zip(ours, ref, strict=True)]
                    for ours, ref in zip(per_seed, theirs, strict=True)
                ]
                diff = statistics.model_seed_ci(differences, n_boot, confidence, seed)
            c["difference"].append(None if diff is None else diff.estimate)
            c["difference_ci"].append(None if diff is None else (diff.low, diff.high))
        report[method] = c
    return {"seeds": labels, "reference": reference, "confidence": confidence, "methods": report}


def markdown_table(report: dict) -> str:
    labels, reference = report["seeds"], report["reference"]
    header = (
        ["Method", "Added latency (ms)"]
        + [f"{label} (%)" for label in labels]
        + ["Spread (pts)", "Pooled (%)"]
    )
    if reference:
        header.append(f"Pooled vs {method_name(reference)} (pts)")
    rows = []
    for method, c in report["methods"].items():
        for i, lat in enumerate(c["latency_s"]):
            lo, hi = c["pooled_ci"][i]
            row = [method_name(method), f"{1000 * lat:.0f}"] + [
                percent(c["seeds"][label][i]) for label in labels
            ]
            row += [
                f"{100 * c['spread'][i]:.0f}",
                f"{100 * c['pooled'][i]:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]",
            ]
            if reference:
                d, ci = c["difference"][i], c["difference_ci"][i]
                row.append(
                    "" if d is None else f"{100 * d:+.0f} [{100 * ci[0]:+.0f}, {100 * ci[1]:+.0f}]"
                )
            rows.append(row)
    return (
        f"**Model seeds** ({', '.join(labels)}): success per seed of models, the spread between "
        f"them, and pooled with a {100 * report['confidence']:.0f}% two-stage bootstrap interval "
        "(model seeds, then trials).\n\n" + markdown(header, rows)
    )


def plot(report: dict, path: str | Path) -> Path:
    """Success vs added latency: each seed thin, the pooled rate bold with its interval."""
    fig, ax = plt.subplots(figsize=(4.8, 3.2))
    for method, c in report["methods"].items():
        style = STYLES.get(method, {"marker": "^", "linestyle": "-."})
        ms = 1000.0 * np.asarray(c["latency_s"], float)
        for label in report["seeds"]:
            ax.plot(
                ms,
                100.0 * np.asarray(c["seeds"][label]),
                color=style.get("color"),
                alpha=0.35,
                linewidth=0.8,
            )
        ax.plot(
            ms, 100.0 * np.asarray(c["pooled"]), label=f"{method_name(method)} (pooled)", **style
        )
        lo, hi = np.asarray(c["pooled_ci"], float).T
        ax.fill_between(ms, 100.0 * lo, 100.0 * hi, color=style.get("color"), alpha=0.12)
    ax.set_xlabel("additional reference latency (ms)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=7)
    ax.set_title(f"model seeds: {', '.join(report['seeds'])} (thin: each seed)", fontsize=8)
    fig.tight_layout()
    return save(fig, path)


def run(
    dirs: list[str | Path],
    out: str | Path,
    labels: list[str] | None = None,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Compare, write model_seeds.json, model_seeds.md and plots/model_seeds.png under out;
    returns the report."""
    from fdl.runs import write_json_atomic

    out = Path(out)
    report = compare(load(dirs, labels), n_boot, confidence, seed)
    out.mkdir(parents=True, exist_ok=True)
    (out / "model_seeds.md").write_text(markdown_table(report) + "\n")
    report["plot"] = str(plot(report, out / "plots" / "model_seeds.png"))
    write_json_atomic(out / "model_seeds.json", report)
    return report
