"""Markdown tables in the layout of the paper's tables (from TrialResult lists; empty string
when not applicable).

    success_table(trials)       Table II: success rate (%) per task + Avg. (mean of the per-task
                                rates), one row per method, and the method's safety stops (trials
                                the simulator's safety reflex ended) over its trials
    interaction_table(trials)   Table III: peak force and completion time, mean +- std over
                                successful trials per platform
    ablation_table(trials)      Table IV: execution / supervision ablation groups, success (%) and
                                peak force per platform
    generalization_table(trials) Table V: unseen objects, success across the tasks and peak force
                                (mean +- std)
    interval_table(stats)       every method x task (and the mean): 95% bootstrap intervals
                                of the three metrics
    latency_table(trials)       success and peak force per additional reference latency and method

Peak force is the filtered estimated contact force of the paper (fdl.evaluate.metrics); the interval
table also reports the true-contact peak. Rows follow the paper's order (baselines, Temporal
Teacher, ForceDelta-VLA, then the ablations) for the methods present; a cell without data (e.g. peak
force with no successful trial) reads "-".
"""

from __future__ import annotations

from fdl.evaluate.metrics import TrialResult, by_key, platform, summarize
from fdl.methods import METHODS, NAMES

ROW_ORDER = NAMES  # the paper's row order: the methods table's
GROUP_TITLES = (
    ("execution", "Execution/component ablations"),
    ("supervision", "Supervision/decomposition ablations"),
)
PLATFORM_NAMES = {"single": "Single", "bimanual": "Biman."}


def task_name(task: str) -> str:
    return task.replace("_", " ").title().replace("Usb", "USB")


def method_name(method: str) -> str:
    return METHODS[method].label if method in METHODS else method


def _methods(trials: list[TrialResult]) -> list[str]:
    present = {t.method for t in trials}
    return [m for m in ROW_ORDER if m in present] + sorted(present - set(ROW_ORDER))


def _tasks(trials: list[TrialResult]) -> list[str]:
    return list(dict.fromkeys(t.task for t in trials))


def _platforms(trials: list[TrialResult]) -> list[str]:
    present = {platform(t.n_arms) for t in trials}
    return [p for p in ("single", "bimanual") if p in present]


def percent(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.1f}"


def _pm(moments: dict) -> str:
    return "-" if moments["mean"] is None else f"{moments['mean']:.1f} ± {moments['std']:.1f}"


def markdown(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "l" + "c" * (len(header) - 1)
    sep = [":--" if a == "l" else ":-:" for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def success_table(trials: list[TrialResult]) -> str:
    """Table II: task success rate (%) per task; Avg. is the mean across the tasks."""
    trials = [t for t in trials if t.study == "main"]
    if not trials:
        return ""
    arms = {t.task: platform(t.n_arms) for t in trials}
    plats = _platforms(trials)
    # single-arm tasks first (stable)
    tasks = sorted(_tasks(trials), key=lambda task: plats.index(arms[task]))
    groups = by_key(trials, "method", "task")
    split = len(plats) > 1  # both platforms: a mean per platform before the mean across all tasks

    def mean(rates: list[float | None]) -> float | None:
        return sum(rates) / len(rates) if rates and None not in rates else None

    rows = []
    for m in _methods(trials):
        rates = {
            task: summarize(groups[(m, task)])["success_rate"] if (m, task) in groups else None
            for task in tasks
        }
        means = [mean([rates[t] for t in tasks if arms[t] == p]) for p in plats] if split else []
        mine = [t for t in trials if t.method == m]
        stops = f"{summarize(mine)['safety_stops']}/{len(mine)}"
        rows.append(
            [method_name(m)]
            + [percent(rates[t]) for t in tasks]
            + [percent(x) for x in means]
            + [percent(mean(list(rates.values()))), stops]
        )
    n = {len(g) for g in groups.values()}
    per = f"{n.pop()} trials" if len(n) == 1 else "trials"
    layout = (
        " Tasks are grouped by platform (single-arm, then bimanual), each with its mean."
        if split
        else ""
    )
    title = (
        f"Task success rate (%) over {per} per method and task; Avg. is the mean across the "
        f"{len(tasks)} task(s); safety stops: trials of the method the simulator's safety reflex "
        f"ended (failures).{layout}"
    )
    header = (
        ["Method"]
        + [task_name(t) for t in tasks]
        + [f"{PLATFORM_NAMES[p]} avg." for p in plats if split]
        + ["Avg.", "Safety stops"]
    )
    return f"**Table II.** {title}\n\n" + markdown(header, rows)


def interaction_table(trials: list[TrialResult]) -> str:
    """Table III: peak force (N) and completion time (s), mean +- std over successful trials
    pooled per platform."""
    trials = [t for t in trials if t.study == "main"]
    if not trials:
        return ""
    plats = _platforms(trials)
    header = (
        ["Method"]
        + [f"Peak force (N) {PLATFORM_NAMES[p]}" for p in plats]
        + [f"Completion (s) {PLATFORM_NAMES[p]}" for p in plats]
    )
    groups = by_key(trials, "method")
    rows = []
    for m in _methods(trials):
        per = {p: summarize([t for t in groups[(m,)] if platform(t.n_arms) == p]) for p in plats}
        rows.append(
            [method_name(m)]
            + [_pm(per[p]["peak_force_n"]) for p in plats]
            + [_pm(per[p]["completion_s"]) for p in plats]
        )
    return (
        "**Table III.** Peak force and completion time, mean ± standard deviation over successful "
        "trials pooled across tasks within each platform.\n\n" + markdown(header, rows)
    )


def ablation_table(trials: list[TrialResult]) -> str:
    """Table IV: ablation groups (each closed by the full model) with success (%) and peak
    force per platform."""
    trials = [t for t in trials if t.study == "main"]
    present = {t.method for t in trials}
    groups = [
        (title, [m for m in ROW_ORDER if METHODS[m].group == group and m in present])
        for group, title in GROUP_TITLES
    ]
    groups = [(name, members) for name, members in groups if members]
    if not groups:
        return ""
    plats = _platforms(trials)
    header = (
        ["Variant"]
        + [f"Success (%) {PLATFORM_NAMES[p]}" for p in plats]
        + [f"Peak force (N) {PLATFORM_NAMES[p]}" for p in plats]
    )
    by_method = by_key(trials, "method")
    rows = []
    for name, members in groups:
        rows.append([f"*{name}*"] + [""] * (len(header) - 1))
        for m in members + (["full"] if "full" in present else []):
            per = {
                p: summarize([t for t in by_method[(m,)] if platform(t.n_arms) == p]) for p in plats
            }
            label = f"**{method_name(m)}**" if m == "full" else method_name(m)
            rows.append(
                [label]
                + [percent(per[p]["success_rate"]) for p in plats]
                + [_pm(per[p]["peak_force_n"]) for p in plats]
            )
    tasks = ", ".join(task_name(t) for t in _tasks(trials))
    return (
        f"**Table IV.** Ablations on {tasks}. Success rate pooled over the trials of each "
        "platform; peak force: mean ± standard deviation over successful trials.\n\n"
        + markdown(header, rows)
    )


def generalization_table(trials: list[TrialResult], variant: str = "unseen") -> str:
    """Table V: trials on the `variant` (unseen objects) env: success across the tasks, peak
    force mean +- std."""
    trials = [t for t in trials if t.study == "main" and t.env_variant == variant]
    if not trials:
        return ""
    groups = by_key(trials, "method")
    rows = []
    for m in _methods(trials):
        s = summarize(groups[(m,)])
        rows.append([method_name(m), percent(s["success_rate"]), _pm(s["peak_force_n"])])
    tasks = ", ".join(task_name(t) for t in _tasks(trials))
    return (
        f"**Table V.** Generalization with unseen objects ({tasks}). Success rate computed across "
        "the tasks; peak force: mean ± standard deviation over successful trials.\n\n"
        + markdown(["Method", "Success rate (%)", "Peak force (N)"], rows)
    )


def _ci(entry: dict | None, scale: float = 1.0, digits: int = 1) -> str:
    if entry is None:
        return "-"
    f = f"{{:.{digits}f}}"
    return (
        f"{f.format(entry['estimate'] * scale)} [{f.format(entry['low'] * scale)}, "
        f"{f.format(entry['high'] * scale)}]"
    )


def interval_table(stats: dict, methods: list[str] | None = None) -> str:
    """Every method x task (and the mean across tasks) with its bootstrap intervals
    (fdl.evaluate.statistics)."""
    if not stats:
        return ""
    methods = (
        [m for m in ROW_ORDER if m in stats] + sorted(set(stats) - set(ROW_ORDER))
        if methods is None
        else methods
    )
    rows, conf = [], None
    for m in methods:
        entry = stats[m]
        for task, values in list(entry["tasks"].items()) + (
            [("mean across tasks", entry["mean"])] if len(entry["tasks"]) > 1 else []
        ):
            conf = conf or next((v["confidence"] for v in values.values() if v), None)
            rows.append(
                [
                    method_name(m),
                    task_name(task) if task in entry["tasks"] else task,
                    _ci(values["success_rate"], 100.0),
                    _ci(values["peak_force_n"]),
                    _ci(values["completion_s"], digits=2),
                    _ci(values.get("peak_true_force_n")),
                ]
            )
    pct = f"{100 * conf:.0f}%" if conf else "95%"
    return (
        f"**Intervals.** Estimate [{pct} interval]: exact (Clopper-Pearson) for success, a "
        "bootstrap over episodes for peak force (filtered estimate), completion time and peak "
        "true contact force over successful trials.\n\n"
        + markdown(
            [
                "Method",
                "Task",
                "Success (%)",
                "Peak force (N)",
                "Completion (s)",
                "Peak true force (N)",
            ],
            rows,
            "llcccc",
        )
    )


PAIRED = {  # quantity -> (scale, column, caption) of paired_table
    "success": (
        100.0,
        "Δ success (pp)",
        "Success rate minus ForceDelta-VLA (full) on the same seeds, percentage points, "
        "with Newcombe's paired interval and McNemar's exact p",
    ),
    "peak_force": (
        1.0,
        "Δ peak force (N)",
        "Peak force (filtered estimate) minus ForceDelta-VLA's over the seeds both succeed in, N, "
        "with a bootstrap interval of the paired differences and Wilcoxon's signed-rank p",
    ),
}


def paired_table(paired: dict, quantity: str = "success") -> str:
    """Differences vs full per method and task with their interval and p, raw and Holm-corrected
    over the
    table (fdl.evaluate.statistics.paired_success_differences / paired_peak_force_differences);
    comparisons without a pair are listed with 0 pairs."""
    scale, column, caption = PAIRED[quantity]
    rows = []
    for m in sorted(paired, key=lambda m: ROW_ORDER.index(m) if m in ROW_ORDER else len(ROW_ORDER)):
        for task, ci in paired[m].items():
            if not ci["n"]:
                rows.append([method_name(m), task_name(task), "", "", "0", "", ""])
                continue
            rows.append(
                [
                    method_name(m),
                    task_name(task),
                    f"{scale * ci['estimate']:+.1f}",
                    f"[{scale * ci['low']:+.1f}, {scale * ci['high']:+.1f}]",
                    str(ci["n"]),
                    f"{ci['p']:.3f}",
                    f"{ci['p_holm']:.3f}{' (firm)' if ci['firm_holm'] else ''}",
                ]
            )
    if not rows:
        return ""
    return (
        f"**Paired differences.** {caption}, raw and Holm-corrected over this table (firm: the "
        "corrected p is below 0.05).\n\n"
        + markdown(
            ["Method", "Task", column, "interval", "pairs", "p", "p (Holm)"], rows, "llccccc"
        )
    )


def latency_table(trials: list[TrialResult]) -> str:
    """Success (%) and peak force (N, successful trials) per additional reference
    latency (ms) and method."""
    if not trials:
        return ""
    methods = _methods(trials)
    groups = by_key(trials, "additional_latency_s", "method")
    latencies = sorted({t.additional_latency_s for t in trials})
    rows = []
    for lat in latencies:
        row = [f"{1000 * lat:.0f}"]
        for m in methods:
            s = summarize(groups.get((lat, m), []))
            row += [percent(s["success_rate"]), _pm(s["peak_force_n"])]
        rows.append(row)
    header = ["Added latency (ms)"] + [
        h
        for m in methods
        for h in (f"{method_name(m)} success (%)", f"{method_name(m)} peak force (N)")
    ]
    tasks = ", ".join(task_name(t) for t in _tasks(trials))
    return (
        f"**Latency sensitivity** ({tasks}): success across the tasks and peak force over "
        "successful trials vs additional reference-action latency.\n\n" + markdown(header, rows)
    )
