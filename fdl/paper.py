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

import re
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from fdl import provenance, runs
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
from fdl.evaluate.specs import method_config
from fdl.experiments import LATENCY_TASKS, TABLE2_METHODS, UNSEEN_TASKS
from fdl.methods import method as method_row
from fdl.studies import UNSEEN_METHODS, latency_study, unseen_config, unseen_study
from fdl.training import upstream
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
    # what computing it trains: the unfinished runs of the method's chain, "<stage>/<run directory
    # name>" (unfinished_runs; none when every run it deploys has finished)
    to_train: tuple[str, ...] = ()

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
                    to_train = unfinished_runs(task_config(cfg, task), method)
                    for ms in latencies:
                        record = found.get((table, task, method, seed, ms))
                        reasons = () if record is None else differences(record, inputs)
                        status = "missing" if record is None else "stale" if reasons else "done"
                        cells.append(Cell(table, task, method, seed, ms, status, reasons, to_train))
    return cells


def unfinished_runs(cfg: DictConfig, method: str) -> tuple[str, ...]:
    """The runs of the method's chain (its deployed stage and those upstream) that have not
    finished, as "<stage>/<run directory name>" (the keys of the evaluations' timing["runs"])."""
    if trained(cfg, method):
        return ()
    mcfg, stage = method_config(cfg, method), method_row(method).deploys
    unfinished = []
    while stage is not None:
        if not runs.finished(mcfg, stage):
            unfinished.append(f"{stage}/{runs.run_dir(mcfg, stage).name}")
        stage = upstream(stage, mcfg)
    return tuple(unfinished)


def run_kind(task: str, run: str) -> str:
    """What a run is, across tasks and model seeds: "<stage>/<run directory name>" without the task
    and the model seed (e.g. stage1/default-small-full)."""
    stage, name = run.split("/", 1)
    return f"{stage}/{re.sub(r'-seed[0-9]+$', '', name.removeprefix(f'{task}-'))}"


def recorded_run_costs(found: list[records_of.Record]) -> dict[tuple[str, str], list[float]]:
    """{(task, run kind): [core-seconds]} of the runs the records' evaluations timed (set-up and
    training, one core each: trainer.threads=1), each run once."""
    seen: dict[tuple[str, str], float] = {}
    for group in costs.evaluations(found):
        timing = group[0].timing or {}
        for task, by_run in (timing.get("runs") or {}).items():
            for run, cost in by_run.items():
                # keyed by the run directory's name alone in the records made before the stage
                key = f"{cost['stage']}/{run.rsplit('/', 1)[-1]}"
                seen[(task, key)] = float(cost.get("setup_s", 0.0)) + float(cost["train_s"])
    out: dict[tuple[str, str], list[float]] = {}
    for (task, run), seconds in seen.items():
        out.setdefault((task, run_kind(task, run)), []).append(seconds)
    return out


def run_cost(recorded: dict[tuple[str, str], list[float]], task: str, run: str) -> float | None:
    """A run's estimated core-seconds: the median of the recorded runs of its kind on its task, else
    of its kind on any task; None where no run of its kind was timed."""
    kind = run_kind(task, run)
    same = recorded.get((task, kind)) or [
        x for (_, k), xs in recorded.items() if k == kind for x in xs
    ]
    return statistics.median(same) if same else None


def to_compute(cells: list[Cell], keep_stale: bool = False) -> list[Cell]:
    wanted = ("missing",) if keep_stale else ("missing", "stale")
    return [c for c in cells if c.status in wanted]


def estimate(
    cells: list[Cell], on_record: list[records_of.Record], profile: str, trials: int = 20
) -> dict:
    """Core-seconds of rollouts and training for the cells, from the records at `profile`: a trial
    at its method's median recorded trial cost (fdl.evaluate.costs.trial_costs), each run the cells
    would train (once per task, however many cells share it) at run_cost. Methods without a
    recorded trial are listed under `unknown`, runs of a kind never timed under `untimed`."""
    mine = [r for r in on_record if r.profile == profile]
    per_trial, recorded = costs.trial_costs(mine), recorded_run_costs(mine)
    rollout_s, unknown = 0.0, set()
    for c in cells:
        if c.method in per_trial:
            rollout_s += statistics.median(per_trial[c.method]) * trials
        else:
            unknown.add(c.method)
    to_train = {(c.task, run) for c in cells for run in c.to_train}  # tables share runs
    timed = {key: run_cost(recorded, *key) for key in to_train}
    return {
        "cells": len(cells),
        "groups": len({c.group for c in cells}),
        "runs_to_train": len(to_train),
        "rollout_core_s": round(rollout_s),
        "training_core_s": round(sum(x for x in timed.values() if x is not None)),
        "unknown": sorted(unknown),
        "untimed": sorted({run_kind(*key) for key, x in timed.items() if x is None}),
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
        f"{cost['training_core_s'] / 3600:.1f} core-h of training ({cost['runs_to_train']} runs to "
        f"train, {len(cost['untimed'])} kinds of them never timed)",
    ]
    lines.append(
        f"{len(cells)} cells: {counts['done']} done, {counts['stale']} stale, {counts['missing']} "
        f"missing; to compute: {cost['cells']} cells, about " + ", ".join(hours)
    )
    if cost["unknown"]:
        lines.append(
            f"no timing on record for {', '.join(cost['unknown'])} (left out of the estimate)"
        )
    if cost["untimed"]:
        lines.append(f"runs never timed (left out of the estimate): {', '.join(cost['untimed'])}")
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
            # Fig. 3's group traces every trial (the count is per method), so the kept ForceDelta
            # trace can be a success wherever the model has one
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
