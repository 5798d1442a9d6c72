"""The variant matrix of docs/architecture.md sec. 6 and its resumable runner (paper
Table II and Table IV).

    matrix = expand(cfg)             # [Variant]: full, the overlay variants, the execution variants
    plan = plan_cells(cfg, matrix, ["usb_insertion"], trials=20)
        # per (variant, task): runs and cell status
    report = run_ablations(cfg, tasks=["usb_insertion"], trials=20, workers=2)
        # train, evaluate, tables

Expansion. One variant per method of the methods table (fdl.methods), never listed here:
  - full: ForceDelta-VLA, the run every comparison is paired with (stages 1-3 of the base config);
  - each method with an overlay (configs/ablations/, configs/baselines/; every file there must
    belong to a method, and sets run.variant to its name). It RETRAINS from the earliest stage whose
    keys (fdl.training.stage_keys) the overlay changes: stage 3 for the supervision ablations (on
    the full teacher; on stage 1 for zero_wrench_query, fdl.training.upstream), stage 1 for the
    baselines (a new teacher family, run.teacher);
  - every other method (no overlay): EXECUTION variants, which change only how the full model is
    executed (the execution ablations and temporal_teacher) and reuse its runs.
The run a variant deploys is the stage fdl.methods names of
fdl.evaluate.specs.method_config(cfg, name).

More: docs/evaluation.md, "The ablation matrix".
"""

from __future__ import annotations

import difflib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from fdl import provenance, runs
from fdl.config import METHOD_OVERLAY_FOLDERS, ConfigError, config_dir
from fdl.evaluate import (
    check_tasks,
    ensure_methods,
    eval_seeds,
    evaluate,
    plan_evaluation,
    statistics,
    tables,
    task_config,
    write_evaluation,
    write_trials,
)
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.rollouts import Backend, env_variant, run_jobs
from fdl.evaluate.specs import method_config
from fdl.methods import METHODS, NAMES
from fdl.runs import STAGES
from fdl.training import stage_keys, upstream

BASE = "full"
# deploy settings that do not change a trial's outcome (statistics, study grids, plots): not
# part of a cell's inputs
NON_TRIAL_DEPLOY_KEYS = (
    "trials",
    "bootstrap_samples",
    "confidence",
    "bootstrap_seed",
    "latency_study_s",
    "contact_threshold_n",
)
CELL_FILE = "cell.json"
MEDIA_FIELDS = (
    "trace_path",
    "video_path",
)  # trial-row paths, relative to the directory of their trials.json


@dataclass(frozen=True)
class Variant:
    """One row of the matrix.

    kind: full | retrain | execution;
    retrain: the first stage trained anew (stage1 | stage3; None unless kind == retrain);
    deploy_stage: the stage whose run the method executes;
    overlay: configs/... path or None;
    group: main (full, direct-execution baselines: Table II) | ablation (Table IV).
    """

    name: str
    kind: str
    retrain: str | None
    deploy_stage: str
    overlay: str | None
    group: str

    @property
    def label(self) -> str:
        return f"retrain {self.retrain}" if self.kind == "retrain" else self.kind


def leaves(cfg: DictConfig) -> dict:
    """Every leaf of a config as {"a.b.c": value} (resolved)."""
    flat: dict = {}

    def walk(node, prefix):
        for key, value in node.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{key}.")
            else:
                flat[f"{prefix}{key}"] = value

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return flat


def _first_changed_stage(base: DictConfig, merged: DictConfig) -> str | None:
    """The earliest stage whose keys (fdl.training.stage_keys) differ between the two configs."""
    a, b = leaves(base), leaves(merged)
    changed = [k for k in a if a[k] != b.get(k)]
    for stage in STAGES:
        keys = stage_keys(stage)
        if any(c == k or c.startswith(f"{k}.") for c in changed for k in keys):
            return stage
    return None


def _chain(cfg: DictConfig, stage: str) -> list[tuple[str, Path]]:
    """(stage, run directory) of the run `stage` of cfg and its upstream runs, upstream first."""
    out = []
    while stage is not None:
        out.append((stage, runs.run_dir(cfg, stage)))
        stage = upstream(stage, cfg)
    return out[::-1]


def _sort_key(name: str) -> tuple:
    return (name != BASE, NAMES.index(name) if name in NAMES else len(NAMES), name)


def _check_base(cfg: DictConfig) -> None:
    if cfg.run.variant != BASE or cfg.run.teacher != BASE:
        raise ConfigError(
            f"the ablation matrix composes each variant's overlay itself: pass the base config "
            f"(run.variant={BASE}, run.teacher={BASE}), not run.variant={cfg.run.variant} "
            f"run.teacher={cfg.run.teacher}; choose variants with --variants"
        )


def _check_overlays(root: Path) -> None:
    """Every overlay file in configs/ablations/ and configs/baselines/ is the overlay of a
    method of fdl.methods."""
    known = {m.overlay for m in METHODS.values() if m.overlay is not None}
    for folder in METHOD_OVERLAY_FOLDERS:
        for path in sorted((root / folder).glob("*.yaml")):
            overlay = f"{folder}/{path.stem}"
            if overlay not in known:
                close = difflib.get_close_matches(path.stem, list(NAMES), n=1)
                raise ConfigError(
                    f"overlay {path} is the overlay of no method of "
                    f"fdl.methods{f' (did you mean {close[0]!r}?)' if close else ''}: add the "
                    "method's row there, or move the file out of the folder"
                )


def expand(cfg: DictConfig) -> list[Variant]:
    """Every method of fdl.methods, classified (see the module doc); full first, then
    the paper's rows."""
    _check_base(cfg)
    root = config_dir()
    _check_overlays(root)
    full_runs = {stage: path for stage, path in _chain(cfg, "stage3")}
    variants: dict[str, Variant] = {}
    for name, row in METHODS.items():
        group = "main" if row.group == "main" else "ablation"
        if row.kind == "full":
            variants[name] = Variant(name, "full", None, row.deploys, None, group)
            continue
        mcfg = method_config(cfg, name)  # checks run.variant == name
        stage = _first_changed_stage(cfg, mcfg)
        chain = _chain(mcfg, row.deploys)
        if row.overlay is None:
            if stage is not None or not all(full_runs.get(s) == run for s, run in chain):
                raise ConfigError(
                    f"variant {name!r} has no overlay but does not execute the full model's runs"
                )
            variants[name] = Variant(name, "execution", None, row.deploys, None, group)
            continue
        path = root / f"{row.overlay}.yaml"
        if stage is None:
            raise ConfigError(f"overlay {path} changes no training key: it is no retrained variant")
        for s, run in chain:
            if STAGES.index(s) >= STAGES.index(stage) and full_runs.get(s) == run:
                raise ConfigError(
                    f"overlay {path} changes {s} keys but its {s} run is the full model's ({run}): "
                    f"set run.teacher (stages 1-2) or run.variant (stage 3) in it"
                )
        variants[name] = Variant(name, "retrain", stage, row.deploys, f"{row.overlay}.yaml", group)
    return [variants[n] for n in sorted(variants, key=_sort_key)]


def select(matrix: list[Variant], names: list[str] | None) -> list[Variant]:
    """The variants named (full is always kept: every comparison is paired with it); all
    when names is None."""
    if not names:
        return list(matrix)
    known = {v.name for v in matrix}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; the matrix has {sorted(known)}")
    keep = set(names) | {BASE}
    return [v for v in matrix if v.name in keep]


# --- cells ----------------------------------------------------------------------------------------


def ablation_root(cfg: DictConfig) -> Path:
    return Path(cfg.run.root) / "ablations" / f"{cfg.run.profile}{runs.model_suffix(cfg)}"


def cell_dir(cfg: DictConfig, task: str, method: str, trials: int) -> Path:
    return ablation_root(cfg) / "cells" / f"{task}-{env_variant(cfg)}-{trials}trials" / method


def report_dir(cfg: DictConfig, tasks: list[str], trials: int) -> Path:
    return ablation_root(cfg) / f"{'+'.join(tasks)}-{env_variant(cfg)}-{trials}trials"


def _rebased(row: dict, cell_dir: Path, out: Path) -> dict:
    """A cell's trial row with its media paths (relative to the cell's directory) relative
    to `out` instead."""
    return {
        k: os.path.relpath(cell_dir / v, out) if k in MEDIA_FIELDS and v else v
        for k, v in row.items()
    }


def _plain(x):
    return json.loads(json.dumps(x))


def cell_inputs(tcfg: DictConfig, variant: Variant, seeds: list[int]) -> dict | None:
    """What a cell's trials depend on; None while a run the variant deploys is unfinished."""
    mcfg = method_config(tcfg, variant.name)
    deployed = []
    for stage, run in _chain(mcfg, variant.deploy_stage):
        metrics = run / "metrics.json"
        if not metrics.is_file():
            return None
        deployed.append(
            {
                "stage": stage,
                "run": runs.run_name(mcfg, stage),
                "metrics": json.loads(metrics.read_text()),
            }
        )
    deploy = {
        k: v
        for k, v in OmegaConf.to_container(tcfg.deploy, resolve=True).items()
        if k not in NON_TRIAL_DEPLOY_KEYS
    }
    return _plain(
        {
            "method": variant.name,
            "task": str(tcfg.task.name),
            "env_variant": env_variant(tcfg),
            "seeds": list(seeds),
            "image_size": int(tcfg.data.image_size),
            "deploy": deploy,
            "runs": deployed,
        }
    )


def read_cell(path: Path) -> dict | None:
    file = path / CELL_FILE
    if not file.is_file():
        return None
    try:
        return json.loads(file.read_text())
    except json.JSONDecodeError:  # written atomically, so only a hand-edited file; treat as missing
        return None


@dataclass
class Cell:
    """One (variant, task) of the plan: its directory, runs (stage, directory, finished) and status.

    status: done (cell.json matches the current inputs) | missing | stale (cell.json from other
    inputs) | untrained (a run it deploys is unfinished: trained first).
    """

    variant: Variant
    task: str
    dir: Path
    seeds: list[int]
    runs: list[tuple[str, Path, bool]]
    status: str
    inputs: dict | None

    @property
    def done(self) -> bool:
        return self.status == "done"


def plan_cells(cfg: DictConfig, matrix: list[Variant], tasks: list[str], trials: int) -> list[Cell]:
    """Every (variant, task) cell with its runs and status (reads files only; trains
    and writes nothing)."""
    cells = []
    for task in check_tasks(cfg, tasks):
        tcfg = task_config(cfg, task)
        seeds = eval_seeds(tcfg, task, trials)
        for v in matrix:
            mcfg = method_config(tcfg, v.name)
            chain = [(s, d, runs.finished(mcfg, s)) for s, d in _chain(mcfg, v.deploy_stage)]
            path = cell_dir(cfg, task, v.name, trials)
            inputs = cell_inputs(tcfg, v, seeds)
            stored = read_cell(path)
            if inputs is None:
                status = "untrained"
            elif stored is None:
                status = "missing"
            else:
                status = "done" if stored.get("inputs") == inputs else "stale"
            cells.append(Cell(v, task, path, seeds, chain, status, inputs))
    return cells


def _clear(out: Path) -> None:
    if out.is_dir():
        shutil.rmtree(out)  # a killed or stale attempt of this very cell


def _cell_record(
    tcfg: DictConfig, variant: Variant, trials: int, out: Path, report: dict, start: float
) -> dict:
    """The record of a cell evaluate() (or write_evaluation) has just written into `out`, written
    as cell.json, last."""
    task = str(tcfg.task.name)
    seeds = eval_seeds(tcfg, task, trials)
    rows = json.loads((out / "trials.json").read_text())["trials"]
    got = sorted(
        r["seed"] for r in rows if r["method"] == variant.name and r.get("study", "main") == "main"
    )
    if got != sorted(seeds):
        raise RuntimeError(f"cell {variant.name}/{task}: evaluated seeds {got} instead of {seeds}")
    inputs = cell_inputs(tcfg, variant, seeds)
    if inputs is None:
        raise FileNotFoundError(
            f"cell {variant.name}/{task}: a run it deploys is unfinished after evaluation"
        )
    record = {
        "inputs": inputs,
        "trials": rows,
        "plots": provenance.portable(list(report.get("plots", [])), tcfg.run.root),
        "eval_s": round(time.perf_counter() - start, 3),
    }
    runs.write_json_atomic(out / CELL_FILE, _plain(record))
    return record


def evaluate_cell(
    tcfg: DictConfig,
    variant: Variant,
    trials: int,
    out: Path,
    workers: int = 1,
    traces: int = 1,
    videos: int = 0,
    progress: bool = True,
) -> dict:
    """Evaluate one cell with fdl.evaluate.evaluate into `out`; returns its record (written as
    cell.json, last)."""
    _clear(out)
    start = time.perf_counter()
    report = evaluate(
        tcfg,
        [variant.name],
        tasks=[str(tcfg.task.name)],
        trials=trials,
        workers=workers,
        out=out,
        traces=traces,
        videos=videos,
        train=False,
        progress=progress,
    )
    return _cell_record(tcfg, variant, trials, out, report, start)


def evaluate_cells(
    cfg: DictConfig,
    cells: list[Cell],
    trials: int,
    backend: Backend,
    workers: int = 1,
    traces: int = 1,
    videos: int = 0,
    progress: bool = True,
) -> dict[tuple[str, str], dict]:
    """Evaluate the cells together on `backend`: the trials of all of them in one stream, so a
    cluster runs the whole matrix at once, and each cell written (cell.json last) as soon as its
    last trial is back; {(variant, task): record}. A cell's trials, outputs and record
    are evaluate_cell's."""
    tcfgs, plans = [task_config(cfg, c.task) for c in cells], []
    for c, tcfg in zip(cells, tcfgs, strict=True):
        _clear(c.dir)
        plans.append(
            plan_evaluation(
                tcfg,
                [c.variant.name],
                tasks=[c.task],
                trials=trials,
                workers=workers,
                out=c.dir,
                traces=traces,
                videos=videos,
                train=False,
            )
        )
    owner = [(k, j) for k, plan in enumerate(plans) for j in range(len(plan.jobs))]
    results: list[list] = [[None] * len(plan.jobs) for plan in plans]
    left = [len(plan.jobs) for plan in plans]
    records: dict[tuple[str, str], dict] = {}

    def arrived(i: int, result) -> None:
        k, j = owner[i]
        results[k][j] = result
        left[k] -= 1
        if left[k] == 0:
            c, plan = cells[k], plans[k]
            record = _cell_record(
                tcfgs[k], c.variant, trials, c.dir, write_evaluation(plan, results[k]), plan.started
            )
            records[(c.variant.name, c.task)] = record
            _log(
                f"cell {len(records)}/{len(cells)} finished: {c.variant.name} on {c.task} "
                f"({record['eval_s']:.0f} s)"
            )

    run_jobs(
        [job for plan in plans for job in plan.jobs],
        workers,
        progress,
        int(cfg.deploy.batch),
        backend,
        on_result=arrived,
    )
    return records


# --- the runner -----------------------------------------------------------------------------------


def _changed(stored: dict | None, cell: Cell) -> list[str]:
    """The inputs of a stale cell that differ from its stored ones (top-level names)."""
    old, new = (stored or {}).get("inputs") or {}, cell.inputs or {}
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k)) or ["inputs"]


def _log(msg: str) -> None:
    print(f"[fdl ablations] {msg}", file=sys.stderr, flush=True)


def describe(cells: list[Cell]) -> str:
    """The matrix as text: per cell the variant, its kind, the runs it trains or reuses, and
    the cell's status."""
    lines = []
    for c in cells:
        v = c.variant
        lines.append(
            f"{v.name:<26} {v.label:<15} {c.task}" + (f"  ({v.overlay})" if v.overlay else "")
        )
        for stage, path, finished in c.runs:
            shared = v.kind == "execution" or (
                v.kind == "retrain" and STAGES.index(stage) < STAGES.index(v.retrain)
            )
            what = "reuse" if finished else ("train (full's run)" if shared else "train")
            lines.append(
                f"    {stage:<7} {'finished' if finished else 'unfinished':<10}  {what:<18}  {path}"
            )
        what = "skip" if c.done else "evaluate"
        lines.append(f"    {'cell':<7} {c.status:<10}  {what:<18}  {c.dir}")
    return "\n".join(lines)


def write_report(
    cfg: DictConfig, cells: list[Cell], records: dict, tasks: list[str], trials: int, timing: dict
) -> dict:
    """The comparison of all cells (tables.md, summary.json, trials.json/.csv);
    returns the report."""
    out = report_dir(cfg, tasks, trials).resolve()
    out.mkdir(parents=True, exist_ok=True)
    results = [
        TrialResult.from_row(_rebased(r, Path(c.dir).resolve(), out))
        for c in cells
        for r in records[(c.variant.name, c.task)]["trials"]
    ]
    main_names = {c.variant.name for c in cells if c.variant.group == "main"}
    main = [t for t in results if t.method in main_names]
    d = cfg.deploy
    n_boot, conf, bseed = int(d.bootstrap_samples), float(d.confidence), int(d.bootstrap_seed)
    stats = statistics.method_statistics(results, n_boot, conf, bseed)
    paired = statistics.paired_success_differences(results, BASE, n_boot, conf, bseed)
    md = {
        "main": tables.success_table(main),
        "interaction": tables.interaction_table(main),
        "ablation": tables.ablation_table(results),
        "paired": tables.paired_table(paired),
        "intervals": tables.interval_table(stats),
    }
    (out / "tables.md").write_text("\n\n".join(v for v in md.values() if v) + "\n")
    plots = [p for c in cells for p in records[(c.variant.name, c.task)].get("plots", [])]
    matrix = list({c.variant.name: asdict(c.variant) for c in cells}.values())
    extra = {
        "methods": [v["name"] for v in matrix],
        "tasks": tasks,
        "env_variant": env_variant(cfg),
        "trials_per_task": trials,
        "seeds": {c.task: c.seeds for c in cells},
    }
    trials_json, trials_csv = write_trials(out, results, extra)
    cell_info = [
        {
            "variant": c.variant.name,
            "task": c.task,
            "dir": str(Path(c.dir).resolve()),
            "status": c.status,
            "eval_s": records[(c.variant.name, c.task)].get("eval_s"),
        }
        for c in cells
    ]
    files = {
        "tables": str(out / "tables.md"),
        "summary": str(out / "summary.json"),
        "trials_json": str(trials_json),
        "trials_csv": str(trials_csv),
    }
    report = {
        "out": str(out),
        **extra,
        "matrix": matrix,
        "cells": cell_info,
        "statistics": stats,
        "paired_vs_full": paired,
        "plots": plots,
        "files": files,
        "timing": timing,
        "environment": provenance.environment(int(d.batch)),
    }
    runs.write_json_atomic(out / "summary.json", provenance.portable(_plain(report), cfg.run.root))
    report["tables"] = md
    return report


def run_ablations(
    cfg: DictConfig,
    *,
    tasks: list[str] | None = None,
    trials: int | None = None,
    workers: int = 1,
    variants: list[str] | None = None,
    traces: int = 1,
    videos: int = 0,
    train: bool = True,
    progress: bool = True,
    backend: Backend | None = None,
) -> dict:
    """Train what the missing cells need, evaluate only those cells, write the
    tables; returns the report.

    backend None: the cells one after the other, each over `workers` processes of this machine; a
    backend (Ray): all of them at once (evaluate_cells). The report adds to write_report's:
    `evaluated` and `skipped` (lists of "variant/task").
    """
    start = time.perf_counter()
    tasks = check_tasks(cfg, tasks or [str(cfg.task.name)])
    trials = int(cfg.deploy.trials if trials is None else trials)
    if trials < 1 or workers < 1:
        raise ValueError(f"trials and workers must be >= 1, got {trials} and {workers}")
    matrix = select(expand(cfg), variants)
    cells = plan_cells(cfg, matrix, tasks, trials)
    todo = [c for c in cells if not c.done]
    skipped = [c for c in cells if c.done]
    if skipped:
        _log(
            f"{len(skipped)} of {len(cells)} cells already finished: "
            f"{', '.join(f'{c.variant.name}/{c.task}' for c in skipped)}"
        )
    for task in (
        tasks
    ):  # train what is unfinished (full first: the others reuse its runs), check the finished runs
        ensure_methods(task_config(cfg, task), [v.name for v in matrix], train=train)
    trained = time.perf_counter()
    records = {(c.variant.name, c.task): read_cell(c.dir) for c in skipped}
    n = f"{trials} trial{'s' if trials != 1 else ''}"
    for i, c in enumerate(todo, 1):
        why = (
            f" (stale: {', '.join(_changed(read_cell(c.dir), c))} changed)"
            if c.status == "stale"
            else ""
        )
        _log(
            f"cell {i}/{len(todo)}{'' if backend is None else ' queued'}: {c.variant.name} "
            f"({c.variant.label}) on {c.task}, {n}{why}"
        )
        if backend is None:
            records[(c.variant.name, c.task)] = evaluate_cell(
                task_config(cfg, c.task),
                c.variant,
                trials,
                c.dir,
                workers=workers,
                traces=traces,
                videos=videos,
                progress=progress,
            )
    if backend is not None and todo:
        records.update(
            evaluate_cells(
                cfg,
                todo,
                trials,
                backend,
                workers=workers,
                traces=traces,
                videos=videos,
                progress=progress,
            )
        )
    timing = {
        "train_s": round(trained - start, 3),
        "eval_s": round(time.perf_counter() - trained, 3),
        "cells": len(cells),
        "cells_evaluated": len(todo),
        "workers": workers,
    }
    timing["total_s"] = round(time.perf_counter() - start, 3)
    report = write_report(cfg, cells, records, tasks, trials, timing)
    report["evaluated"] = [f"{c.variant.name}/{c.task}" for c in todo]
    report["skipped"] = [f"{c.variant.name}/{c.task}" for c in skipped]
    return report
