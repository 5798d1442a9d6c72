"""The paper's tables of record as cells: planned against the records, estimated, computed.

    cells = plan(["table2", "latency"], "small", seeds=[0, 1], overrides=["trainer.threads=1"])
    print(describe(cells, estimate(cells, records.load("results"), "small")))
    compute(cells, "small", results="results")   # one evaluation per (table, task, model seed)

A cell is a record's key (table, task, method, model seed, additional latency): `table2` holds
Tables II and III (TABLE2_METHODS on every task), `latency` Fig. 4 (LATENCY_METHODS on LATENCY_TASKS
at deploy.latency_study_s), `unseen` Table V (UNSEEN_METHODS on UNSEEN_TASKS' unseen variants);
Table IV is `fdl ablations --record`'s own resumable matrix. A cell is `done` when its record has
the config digest, code digest (fdl.provenance.code_digest), library versions and evaluation seeds
the cell would have now, `stale` (naming what differs) when its record has others, `missing`
without one. compute() evaluates every cell that is not done (keep_stale: only the missing ones),
a group at a time, and writes the group's records as soon as its evaluation ends: a rerun resumes
at the group, and inside it at the trial (the evaluation's journal). The Table II group of
button_pressing with ForceDelta also keeps Fig. 3's trace (fdl.evaluate.trace_record).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from fdl import provenance
from fdl.config import compose
from fdl.evaluate import (
    LATENCY_METHODS,
    costs,
    eval_seeds,
    evaluate,
    task_config,
    trace_record,
    trained,
)
from fdl.evaluate import records as records_of
from fdl.experiments import LATENCY_TASKS, TABLE2_METHODS, UNSEEN_TASKS
from fdl.studies import UNSEEN_METHODS, latency_study, unseen_config, unseen_study
from sim import TASKS

TABLES = ("table2", "latency", "unseen")
TABLE_TASKS = {"table2": tuple(TASKS), "latency": LATENCY_TASKS, "unseen": UNSEEN_TASKS}
TABLE_METHODS = {"table2": TABLE2_METHODS, "latency": LATENCY_METHODS, "unseen": UNSEEN_METHODS}


@dataclass(frozen=True)
class Cell:
    """One cell of a table and its record's status: done, stale (reasons: what differs), missing."""

    table: str
    task: str
    method: str
    model_seed: int
    additional_latency_ms: int
    status: str
    reasons: tuple[str, ...] = ()
    trained: bool = False  # every run it deploys has finished (computing it trains nothing)

    @property
    def group(self) -> tuple[str, str, int]:
        return self.table, self.task, self.model_seed


def group_config(
    table: str, task: str, model_seed: int, profile: str, overrides: list[str]
) -> DictConfig:
    """The configuration a group's evaluation runs with (its digest: the records' config_sha256)."""
    cfg = compose([profile, f"tasks/{task}"], [*overrides, f"run.seed={model_seed}"])
    return unseen_config(cfg) if table == "unseen" else cfg


def latency_grid_ms(cfg: DictConfig) -> list[int]:
    """The latency study's added latencies (deploy.latency_study_s) in the records' milliseconds."""
    return sorted({round(1000.0 * float(x)) for x in cfg.deploy.latency_study_s})


def current_inputs(cfg: DictConfig, trials: int, code: str, packages: dict) -> dict:
    """What a cell's record must hold to be current: the config's digest, the code digest (`code`),
    library versions (`packages`) and the evaluation seeds."""
    task = str(cfg.task.name)
    return {
        "config": records_of.config_digest(OmegaConf.to_container(cfg, resolve=True)),
        "code": code,
        "packages": packages,
        "seeds": tuple(eval_seeds(task_config(cfg, task), task, trials)),
    }


def differences(record: records_of.Record, inputs: dict) -> tuple[str, ...]:
    """The inputs (config, code, packages, seeds) in which a record differs from `inputs`."""
    made = {
        "config": record.config_sha256,
        "code": record.environment.get("code", {}).get("sha256"),
        "packages": record.environment.get("packages"),
        "seeds": tuple(record.seeds),
    }
    return tuple(k for k in inputs if made[k] != inputs[k])


def plan(
    tables: list[str],
    profile: str,
    *,
    seeds: list[int],
    tasks: list[str] | None = None,
    methods: list[str] | None = None,
    overrides: list[str] | None = None,
    trials: int = 20,
    results: str | Path = "results",
) -> list[Cell]:
    """Every cell of `tables` (each table's tasks and methods, or those of `tasks` and `methods` it
    has) with its status."""
    unknown = [t for t in tables if t not in TABLES]
    if unknown:
        raise ValueError(
            f"unknown tables {unknown}; choose from {TABLES} (Table IV: fdl ablations)"
        )
    found = {
        (r.table, r.task, r.method, r.model_seed, r.additional_latency_ms): r
        for r in records_of.load(results)
    }
    code = provenance.code_digest()["sha256"]
    packages = {name: provenance.version(name) for name in provenance.PACKAGES}
    cells = []
    for table in tables:
        for task in [t for t in TABLE_TASKS[table] if tasks is None or t in tasks]:
            for seed in seeds:
                cfg = group_config(table, task, seed, profile, list(overrides or []))
                inputs = current_inputs(cfg, trials, code, packages)
                latencies = latency_grid_ms(cfg) if table == "latency" else [0]
                for method in [m for m in TABLE_METHODS[table] if methods is None or m in methods]:
                    made = trained(task_config(cfg, task), method)
                    for ms in latencies:
                        record = found.get((table, task, method, seed, ms))
                        reasons = () if record is None else differences(record, inputs)
                        status = "missing" if record is None else "stale" if reasons else "done"
                        cells.append(Cell(table, task, method, seed, ms, status, reasons, made))
    return cells


def to_compute(cells: list[Cell], keep_stale: bool = False) -> list[Cell]:
    wanted = ("missing",) if keep_stale else ("missing", "stale")
    return [c for c in cells if c.status in wanted]


def estimate(
    cells: list[Cell], on_record: list[records_of.Record], profile: str, trials: int = 20
) -> dict:
    """Core-seconds of rollouts and training for the cells, from the records at `profile`: a trial
    at its method's median recorded trial cost (fdl.evaluate.costs.trial_costs), each (task, model
    seed) with a cell whose runs are unfinished at the median training time of the recorded
    evaluations that trained. Methods without a recorded trial
    are listed under `unknown`."""
    mine = [r for r in on_record if r.profile == profile]
    per_trial = costs.trial_costs(mine)
    spent = [
        g[0].timing["train_s"]
        for g in costs.evaluations(mine)
        if g[0].timing and g[0].timing.get("train_s", 0) > 60  # an evaluation that trained
    ]
    rollout_s, unknown = 0.0, set()
    for c in cells:
        if c.method in per_trial:
            rollout_s += statistics.median(per_trial[c.method]) * trials
        else:
            unknown.add(c.method)
    groups = {c.group for c in cells}
    untrained = {(c.task, c.model_seed) for c in cells if not c.trained}  # tables share runs
    training_s = statistics.median(spent) * len(untrained) if spent else None
    return {
        "cells": len(cells),
        "groups": len(groups),
        "untrained": len(untrained),
        "rollout_core_s": round(rollout_s),
        "training_core_s": None if training_s is None else round(training_s),
        "unknown": sorted(unknown),
    }


def describe(cells: list[Cell], cost: dict) -> str:
    """The plan as text: per group its cells by status (a stale one with what differs), then counts
    and the estimate."""
    lines = []
    for group in dict.fromkeys(c.group for c in cells):
        by_status: dict[str, list[str]] = {}
        for c in (c for c in cells if c.group == group):
            status = c.status + (f" ({', '.join(c.reasons)} differ)" if c.reasons else "")
            latency = f"@{c.additional_latency_ms}ms" if c.table == "latency" else ""
            by_status.setdefault(status, []).append(c.method + latency)
        parts = [f"{status}: {' '.join(names)}" for status, names in by_status.items()]
        lines.append(f"{group[0]} {group[1]} seed {group[2]} | " + " | ".join(parts))
    counts = {s: sum(c.status == s for c in cells) for s in ("done", "stale", "missing")}
    hours = [
        f"{cost['rollout_core_s'] / 3600:.1f} core-h of rollouts",
        "training unknown (no record timed one)"
        if cost["training_core_s"] is None
        else f"{cost['training_core_s'] / 3600:.1f} core-h of training "
        f"({cost['untrained']} task and model seed pairs to train)",
    ]
    lines.append(
        f"{len(cells)} cells: {counts['done']} done, {counts['stale']} stale, {counts['missing']} "
        f"missing; to compute: {cost['cells']} cells, about " + ", ".join(hours)
    )
    if cost["unknown"]:
        lines.append(
            f"no timing on record for {', '.join(cost['unknown'])} (left out of the estimate)"
        )
    return "\n".join(lines)


def compute(
    cells: list[Cell],
    profile: str,
    *,
    overrides: list[str] | None = None,
    trials: int = 20,
    results: str | Path = "results",
    command: str | None = None,
    log: Callable[[str], None] = print,
    **evaluate_args,
) -> list[Path]:
    """Evaluate the cells group by group (training what they need), writing each group's records to
    `results` as soon as its evaluation ends; returns the records written."""
    written = []
    for table, task, seed in dict.fromkeys(c.group for c in cells):
        methods = list(dict.fromkeys(c.method for c in cells if c.group == (table, task, seed)))
        cfg = group_config(table, task, seed, profile, list(overrides or []))
        out = (
            Path(cfg.run.root)
            / "paper"
            / table
            / f"{task}-{profile}-seed{seed}-{'+'.join(methods)}"
        )
        log(f"[fdl paper] {table} {task} seed {seed}: {', '.join(methods)} -> {out}")
        if table == "latency":
            report = latency_study(
                cfg,
                tasks=[task],
                methods=methods,
                trials=trials,
                out=out,
                **evaluate_args,
            )
        elif table == "unseen":
            report = unseen_study(
                cfg, tasks=[task], methods=methods, trials=trials, out=out, **evaluate_args
            )
        else:
            # Fig. 3's group traces every ForceDelta trial, so its figure can show a success
            traced = task == trace_record.TASK and trace_record.METHOD in methods
            report = evaluate(
                cfg,
                methods,
                tasks=[task],
                trials=trials,
                out=out,
                **({"traces": trials} if traced else {}),
                **evaluate_args,
            )
        for path in records_of.write(report["out"], table, results, command):
            written.append(path)
            log(f"recorded {path}")
        if table == "table2" and (kept := trace_record.write(report["out"], results, command)):
            written.append(kept)
            log(f"kept Fig. 3's trace {kept}")
    return written
