"""What the tables of record cost, from the records' timings (`fdl report`: BENCHMARKS.md).

    per_trial = trial_costs(found)     # {method: [rollout core-seconds of each recorded trial]}
    text = costs_block(found)          # markdown: per table, per stage, per method

An evaluation is the records sharing a command, task and model seed (one `fdl eval`, one group of
`fdl paper`). Its timing says what it cost on its machine: train_s, the wall seconds it spent
making what it deploys (collection, each stage's training and target extraction, in one process;
reused runs cost it nothing), and eval_s x workers, the core-seconds of its rollouts. A trial's
rollout cost is its wall time scaled so that an evaluation's trials add up to its rollout
core-seconds (lockstep batches overlap their trials' wall times); a record without timing counts
its trials' wall times (an upper bound, marked). Per stage, where records list their runs' costs
(timing.runs: setup_s, the data and targets; train_s, the optimisation), each run counts once.
"""

from __future__ import annotations

import statistics

from fdl.evaluate.records import Record


def evaluations(found: list[Record]) -> list[list[Record]]:
    """The records grouped by the evaluation that made them (command, table, task, model seed: one
    `fdl paper` command evaluates each table's group of a task and model seed on its own)."""
    groups: dict[tuple, list[Record]] = {}
    for r in found:
        groups.setdefault((r.command, r.table, r.task, r.model_seed), []).append(r)
    return list(groups.values())


def rollout_scale(group: list[Record]) -> float | None:
    """Core-seconds per second of trial wall time in one evaluation; None without timing."""
    timing, walls = group[0].timing, sum(t.wall_s for r in group for t in r.trials)
    if not timing or walls <= 0:
        return None
    return timing["eval_s"] * timing.get("workers", 1) / walls


def trial_costs(found: list[Record]) -> dict[str, list[float]]:
    """{method: the rollout core-seconds of each of its recorded trials} (module doc)."""
    costs: dict[str, list[float]] = {}
    for group in evaluations(found):
        scale = rollout_scale(group) or 1.0
        for r in group:
            costs.setdefault(r.method, []).extend(scale * t.wall_s for t in r.trials)
    return costs


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f}"


def costs_block(found: list[Record]) -> str:
    """The markdown of BENCHMARKS.md's generated costs block ("No records yet." without records)."""
    if not found:
        return "No records yet."
    lines = [
        "| table | profile | evaluations | cells | trials | training core-h | rollout core-h |",
        "|---|---|---|---|---|---|---|",
    ]
    stages: dict[str, dict[str, float]] = {}
    for table, profile in sorted({(r.table, r.profile) for r in found}):
        groups = [g for g in evaluations(found) if (g[0].table, g[0].profile) == (table, profile)]
        timed = [g[0].timing["train_s"] for g in groups if g[0].timing]
        rollout = sum(
            (rollout_scale(g) or 1.0) * sum(t.wall_s for r in g for t in r.trials) for g in groups
        )
        untimed = sum(1 for g in groups if not g[0].timing)
        cells = sum(len(g) for g in groups)
        trials = sum(len(r.trials) for g in groups for r in g)
        mark = f" ({untimed} untimed: wall-time bound)" if untimed else ""
        lines.append(
            f"| {table} | {profile} | {len(groups)} | {cells} | {trials} "
            f"| {_hours(sum(timed)) if timed else '-'} "
            f"| {_hours(rollout)}{mark} |"
        )
        for g in groups:
            for task_runs in ((g[0].timing or {}).get("runs") or {}).values():
                for run, cost in task_runs.items():
                    spent = sum(cost.get(k) or 0.0 for k in ("setup_s", "train_s"))
                    stages.setdefault(cost["stage"], {})[run] = spent
    lines += ["", "| method | trials | rollout core-s per trial (median) |", "|---|---|---|"]
    for method, costs in sorted(trial_costs(found).items()):
        lines.append(f"| {method} | {len(costs)} | {statistics.median(costs):.1f} |")
    if stages:
        lines += ["", "| stage | runs | core-h (set-up and training) |", "|---|---|---|"]
        for stage, by_run in sorted(stages.items()):
            lines.append(f"| {stage} | {len(by_run)} | {_hours(sum(by_run.values()))} |")
    return "\n".join(lines)
