"""The evaluation pipeline: ensure the methods' runs, run every paired trial, write the outputs.

    report = evaluate(cfg, ["full", "temporal_teacher", "reference_only"], trials=20, workers=2)
    report["tables"]["success"]          # Table II markdown; report["files"] lists what was written

evaluate runs the three steps; plan_evaluation does steps 1-2 and runs no trial, write_evaluation
writes step 3 from the results (for callers that run the trials of several evaluations together):

  1. ensure_methods: unless train=False, train what the methods need and is unfinished
     (fdl.training.ensure of each fdl.evaluate.specs.method_config to the stage fdl.methods deploys)
  2. trials of every (task, seed, method) with the paired seeds of rollouts.eval_seeds; optionally
     the latency study (LATENCY_METHODS at every deploy.latency_study_s additional latency)
  3. outputs in `out` (default <run.root>/eval/<tasks>-<env variant>-<profile>/):
     config.yaml     the resolved base config
     trials.json     every trial (rows) + seeds, methods, tasks; trials.csv the same rows
                     (trace_path and video_path relative to this directory)
     summary.json    per method x task summaries, bootstrap intervals, paired success
                     differences vs full, latency curves, timings, the environment
                     (fdl.provenance); its paths are relative to run.root
     tables.md       Tables II-V (where applicable), intervals, latency table
     plots/          trace_<method>.png (one contact episode per method), latency_sensitivity.png,
                     cache_age.png (latency study: deployed vs trained cache ages, age_report)
     cache_age.json  latency study: per study point the cache ages of the executed student
                     corrections (quantiles, histogram, fraction outside the trained range)
                     beside the training ones
     traces/         <method>-<task>-<seed>.npz per-tick traces (fdl.deploy.trace)
     videos/         <method>-<task>-<seed>.gif of the external camera (when videos > 0)
     tb/             TensorBoard scalars eval/<task>/<method>/<metric>, eval/mean/<method>/<metric>,
                     eval/latency/<method>/<metric> (step = additional latency in ms)
"""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from fdl import provenance, runs
from fdl.config import for_task
from fdl.deploy.loop import AgentConfig
from fdl.evaluate import journal, plots, statistics, tables
from fdl.evaluate.age_report import cache_age_report, trained_cache_age
from fdl.evaluate.metrics import ROW_FIELDS, TrialResult, by_key, contact_events, summarize
from fdl.evaluate.rollouts import (
    Backend,
    TrialJob,
    check_disjoint,
    env_variant,
    eval_seeds,
    run_jobs,
    trial_jobs,
    with_latency,
)
from fdl.evaluate.specs import method_config, policy_spec
from fdl.methods import method as fdl_method
from fdl.training import check_config, ensure, upstream
from sim import TASKS, make_env

# the methods of the latency study (Fig. 4): ForceDelta, the Temporal Teacher and the three
# rivals built against delay
LATENCY_METHODS = ("full", "temporal_teacher", "rtc", "rtc_trained", "a2c2")
PREFERRED_TRACE_TASK = "button_pressing"  # the paper's qualitative figure


def _has_variant(task: str, variant: str) -> bool:
    try:
        make_env(task, variant=variant, seed=0, cameras=False).close()
    except ValueError:
        return False
    return True


def check_tasks(cfg: DictConfig, tasks: list[str]) -> list[str]:
    """The tasks (duplicates dropped) once each is a task of sim.TASKS with the env variants cfg
    needs: task.variant (training data) and the evaluation's env variant
    (deploy.env_variant, else task.variant).

    Raises ValueError naming the bad tasks and listing the valid ones; every entry point that takes
    task names (evaluate, the studies, the ablation matrix, task_config) checks here before it
    trains or writes anything.
    """
    tasks = list(dict.fromkeys(str(t) for t in tasks))
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(
            f"unknown task{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
            f"valid tasks: {', '.join(TASKS)}"
        )
    for variant, key in (
        (str(cfg.task.variant), "task.variant"),
        (env_variant(cfg), "the evaluation env variant"),
    ):
        missing = [t for t in tasks if not _has_variant(t, variant)]
        if missing:
            having = [t for t in TASKS if _has_variant(t, variant)]
            raise ValueError(
                f"task{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
                f"{'have' if len(missing) > 1 else 'has'} no {variant!r} env variant ({key}); "
                f"valid tasks for it: {', '.join(having) or 'none'}"
            )
    return tasks


def task_config(cfg: DictConfig, task: str) -> DictConfig:
    """cfg for `task` (fdl.config.for_task: the task's cameras follow it); the task is checked
    first (check_tasks)."""
    check_tasks(cfg, [task])
    return for_task(cfg, task)


def check_finished_run(cfg: DictConfig, stage: str) -> None:
    """fdl.training's config check on a finished run and on its whole upstream chain."""
    while stage is not None:
        check_config(cfg, stage)
        stage = upstream(stage, cfg)


def _chain_finished(cfg: DictConfig, stage: str) -> bool:
    while stage is not None:
        if not runs.finished(cfg, stage):
            return False
        stage = upstream(stage, cfg)
    return True


def run_costs(cfg: DictConfig, methods: list[str]) -> dict[str, dict]:
    """{"<stage>/<run directory name>": {"stage", "setup_s", "train_s"}} of every run of the
    methods' chains that timed itself (its timing.json, fdl.training); the stage is part of the key
    because a method's runs of every stage share one directory name."""
    costs = {}
    for method in methods:
        mcfg, stage = method_config(cfg, method), fdl_method(method).deploys
        while stage is not None:
            path = runs.run_dir(mcfg, stage) / "timing.json"
            if path.is_file():
                costs[f"{stage}/{path.parent.name}"] = {
                    "stage": stage,
                    **json.loads(path.read_text()),
                }
            stage = upstream(stage, mcfg)
    return costs


def trained(cfg: DictConfig, method: str) -> bool:
    """Whether every run the method deploys (its stage and those upstream) has finished."""
    return _chain_finished(method_config(cfg, method), fdl_method(method).deploys)


def ensure_methods(cfg: DictConfig, methods: list[str], train: bool = True) -> list[str]:
    """Train (or, with train=False, require) the runs the methods deploy; returns the
    run directories used.

    A finished chain is checked against this config like fdl.training.ensure does
    (check_finished_run) and reused; anything unfinished is trained by fdl.training.ensure.
    """
    done: list[str] = []
    for method in methods:
        mcfg, stage = method_config(cfg, method), fdl_method(method).deploys
        run = str(runs.run_dir(mcfg, stage))
        if run in done:
            continue
        if _chain_finished(mcfg, stage):
            check_finished_run(mcfg, stage)
        elif train:
            print(
                f"[fdl eval] training {stage} (and what it needs) for {method}: {run}",
                file=sys.stderr,
            )
            ensure(stage, mcfg)
        else:
            raise FileNotFoundError(
                f"method {method!r} needs the finished run {run} and its upstream runs: run "
                f"without --no-train, or `fdl train {stage} ...` first"
            )
        done.append(run)
    return done


def _output_dir(cfg: DictConfig, tasks: list[str], out: str | Path | None) -> Path:
    if out is not None:
        return Path(out)
    return (
        Path(cfg.run.root)
        / "eval"
        / f"{'+'.join(tasks)}-{env_variant(cfg)}-{cfg.run.profile}{runs.model_suffix(cfg)}"
    )


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def _write_json(path: Path, payload) -> None:
    runs.write_json_atomic(path, json.loads(json.dumps(payload, default=_json_default)))


def write_trials(out: Path, trials: list[TrialResult], extra: dict) -> tuple[Path, Path]:
    """trials.json (rows + extra) and trials.csv (rows)."""
    rows = [t.row() for t in trials]
    _write_json(out / "trials.json", {**extra, "trials": rows})
    with open(out / "trials.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(ROW_FIELDS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return out / "trials.json", out / "trials.csv"


def _save_media(out: Path, trials: list[TrialResult]) -> None:
    """Traces as .npz and videos as .gif; records their paths, relative to `out`, on the trials (and
    drops the frames). A trial whose media are saved already (its trace_path set: a journaled trial)
    is left as it is."""
    for t in trials:
        if t.trace_path is not None:
            continue
        stem = f"{t.method}-{t.task}-{t.seed}" + (
            f"-lat{round(1000 * t.additional_latency_s)}ms" if t.study != "main" else ""
        )
        if t.trace is not None:
            path = out / "traces" / f"{stem}.npz"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, **t.trace)
            t.trace_path = str(path.relative_to(out))
        if t.frames:
            from PIL import Image

            path = out / "videos" / f"{stem}.gif"
            path.parent.mkdir(parents=True, exist_ok=True)
            scale = max(1, 192 // max(t.frames[0].shape[:2]))
            images = [
                Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
                for f in t.frames
            ]
            images[0].save(
                path, save_all=True, append_images=images[1:], duration=1000 / 30, loop=0
            )
            t.video_path = str(path.relative_to(out))
            t.frames = None


# what an evaluation writes into its output directory besides its tables (other files there are left
# alone, e.g. the dataset plot `make demo` puts into plots/)
MEDIA = (
    "traces/*.npz",
    "videos/*.gif",
    "plots/trace_*.png",
    "plots/latency_sensitivity.png",
    "plots/cache_age.png",
)


def _remove_stale_media(out: Path, written: set[Path]) -> None:
    """Remove the traces, videos and plots an earlier evaluation left in `out` that this one did not
    write (the media of methods, tasks or seeds it does not evaluate)."""
    for pattern in MEDIA:
        for path in out.glob(pattern):
            if path not in written:
                path.unlink()


def _pick_trace(trials: list[TrialResult], threshold_n: float) -> TrialResult | None:
    """A contact episode: the first traced successful trial with contact, else the traced
    trial with most force."""
    traced = [t for t in trials if t.trace is not None]
    if not traced:
        return None
    contact = [t for t in traced if t.peak_force_n > threshold_n]
    ok = [t for t in contact if t.success]
    return ok[0] if ok else max(traced, key=lambda t: t.peak_force_n)


def trace_plots(out: Path, trials: list[TrialResult], threshold_n: float) -> dict[str, dict]:
    """One trace plot per method (on button_pressing when evaluated, else the first
    task with traces)."""
    traced = [t for t in trials if t.trace is not None and t.study == "main"]
    if not traced:
        return {}
    tasks = list(dict.fromkeys(t.task for t in traced))
    task = PREFERRED_TRACE_TASK if PREFERRED_TRACE_TASK in tasks else tasks[0]
    made = {}
    for (method,), group in by_key([t for t in traced if t.task == task], "method").items():
        pick = _pick_trace(group, threshold_n)
        path = out / "plots" / f"trace_{method}.png"
        title = (
            f"{tables.method_name(method)} on {tables.task_name(task)} (seed {pick.seed}, "
            f"{'success' if pick.success else 'failure'}, peak {pick.peak_force_n:.1f} N)"
        )
        events = plots.plot_trace(pick.trace, path, title=title, threshold_n=threshold_n)
        made[method] = {"path": str(path), "task": task, "seed": pick.seed, "events": events}
    return made


def latency_curves(trials: list[TrialResult], n_boot: int, confidence: float, seed: int) -> dict:
    """Per method and additional latency: success across tasks and peak force over successful
    trials (+ intervals)."""
    curves: dict = {}
    for (method,), rows in by_key(trials, "method").items():
        c = {
            "latency_s": [],
            "success": [],
            "success_ci": [],
            "peak_force_n": [],
            "peak_ci": [],
            "n": [],
        }
        for lat, group in sorted(by_key(rows, "additional_latency_s").items()):
            per_task = [sorted(g, key=lambda t: t.trial) for g in by_key(group, "task").values()]
            peak = [np.array([t.peak_force_n for t in g], float) for g in per_task]
            mask = [np.array([t.success for t in g], bool) for g in per_task]
            s_ci = statistics.success_across_tasks(mask, n_boot, confidence, seed)
            p_ci = statistics.stratified_ci(peak, mask, n_boot, confidence, seed)
            c["latency_s"].append(lat[0])
            c["success"].append(s_ci.estimate)
            c["success_ci"].append((s_ci.low, s_ci.high))
            c["peak_force_n"].append(None if p_ci is None else p_ci.estimate)
            c["peak_ci"].append(None if p_ci is None else (p_ci.low, p_ci.high))
            c["n"].append(sum(len(g) for g in per_task))
        curves[method] = c
    return curves


def _tensorboard(out: Path, stats: dict, curves: dict) -> Path:
    from torch.utils.tensorboard import SummaryWriter

    path = out / "tb"
    if path.is_dir():
        shutil.rmtree(path)  # this evaluation's own logs: a rerun replaces them
    writer = SummaryWriter(log_dir=str(path))
    try:
        for method, entry in stats.items():
            scopes = [(task, values) for task, values in entry["tasks"].items()] + [
                ("mean", entry["mean"])
            ]
            for scope, values in scopes:
                for metric, ci in values.items():
                    if ci is not None:
                        writer.add_scalar(f"eval/{scope}/{method}/{metric}", ci["estimate"], 0)
        for method, c in curves.items():
            for i, lat in enumerate(c["latency_s"]):
                step = int(round(1000 * lat))
                writer.add_scalar(f"eval/latency/{method}/success_rate", c["success"][i], step)
                if c["peak_force_n"][i] is not None:
                    writer.add_scalar(
                        f"eval/latency/{method}/peak_force_n", c["peak_force_n"][i], step
                    )
    finally:
        writer.close()
    return path


@dataclasses.dataclass
class Evaluation:
    """An evaluation planned (plan_evaluation): its runs ensured, its trials as jobs, and what
    its report needs."""

    cfg: DictConfig
    methods: list[str]
    tasks: list[str]
    trials: int
    task_cfgs: dict[str, DictConfig]
    seeds: dict[str, list[int]]
    latency_seeds: dict[str, list[int]]
    latency_study: bool
    study_methods: list[str]  # the latency study's methods (LATENCY_METHODS unless named)
    study_latencies: list[float]
    out: Path
    jobs: list[TrialJob]
    workers: int
    started: float  # time.perf_counter() at the start and once the runs were ensured
    trained: float


def evaluate(
    cfg: DictConfig,
    methods: list[str],
    *,
    tasks: list[str] | None = None,
    trials: int | None = None,
    workers: int = 1,
    out: str | Path | None = None,
    traces: int = 1,
    videos: int = 0,
    latency_study: bool = False,
    latencies: list[float] | None = None,
    latency_trials: int | None = None,
    latency_methods: list[str] | None = None,
    train: bool = True,
    progress: bool = True,
    backend: Backend | None = None,
) -> dict:
    """Ensure, run and report an evaluation (see the module doc) on `backend` (None: this machine's
    processes, else fdl.evaluate.ray_backend's; the results do not depend on it); returns the report
    (paths, tables, numbers)."""
    plan = plan_evaluation(
        cfg,
        methods,
        tasks=tasks,
        trials=trials,
        workers=workers,
        out=out,
        traces=traces,
        videos=videos,
        latency_study=latency_study,
        latencies=latencies,
        latency_trials=latency_trials,
        latency_methods=latency_methods,
        train=train,
    )
    batch = int(cfg.deploy.batch)
    with journal.claim(plan.out):
        record = journal.Journal(plan.out, journal.plan_key(plan.jobs, batch))
        results = record.finished()
        todo = journal.pending(plan.jobs, batch, results)

        def keep(
            j: int, result: TrialResult
        ) -> None:  # as each trial ends: its media, then its journal line
            _save_media(plan.out, [result])
            record.append(todo[j], result)

        ran = run_jobs(
            [plan.jobs[i] for i in todo], workers, progress, batch, backend, on_result=keep
        )
        for (
            i,
            result,
        ) in results.items():  # resumed trials: their traces from the files they were saved to
            if result.trace_path is not None and i not in todo:
                with np.load(plan.out / result.trace_path) as saved:
                    result.trace = {k: saved[k] for k in saved.files}
        results |= dict(zip(todo, ran, strict=True))
        report = write_evaluation(plan, [results[i] for i in range(len(plan.jobs))])
        record.remove()
    return report


def plan_evaluation(
    cfg: DictConfig,
    methods: list[str],
    *,
    tasks: list[str] | None = None,
    trials: int | None = None,
    workers: int = 1,
    out: str | Path | None = None,
    traces: int = 1,
    videos: int = 0,
    latency_study: bool = False,
    latencies: list[float] | None = None,
    latency_trials: int | None = None,
    latency_methods: list[str] | None = None,
    train: bool = True,
) -> Evaluation:
    """Steps 1-2 of an evaluation without running a trial: the runs ensured, the jobs of every trial
    (evaluate's args)."""
    start = time.perf_counter()
    methods = list(dict.fromkeys(methods))
    for m in methods:
        fdl_method(m)  # unknown names fail before anything trains
    tasks = check_tasks(cfg, tasks or [str(cfg.task.name)])  # before anything trains or is written
    trials = int(cfg.deploy.trials if trials is None else trials)
    d = cfg.deploy
    study_latencies = (
        [float(x) for x in (d.latency_study_s if latencies is None else latencies)]
        if latency_study
        else []
    )
    study_methods = list(latency_methods or LATENCY_METHODS) if latency_study else []
    for m in study_methods:
        fdl_method(m)
    task_cfgs = {task: task_config(cfg, task) for task in tasks}

    for tcfg in task_cfgs.values():
        ensure_methods(tcfg, list(dict.fromkeys(methods + study_methods)), train=train)
    trained = time.perf_counter()

    seeds = {task: eval_seeds(tcfg, task, trials) for task, tcfg in task_cfgs.items()}
    jobs = []
    for task, tcfg in task_cfgs.items():
        check_disjoint(tcfg, seeds[task])
        jobs += trial_jobs(tcfg, methods, seeds[task], traces=traces, videos=videos)
    base_latency = float(d.additional_latency_s)
    latency_seeds = {
        task: eval_seeds(tcfg, task, int(latency_trials or trials))
        for task, tcfg in task_cfgs.items()
    }
    for lat in study_latencies:
        for task, tcfg in task_cfgs.items():
            reuse = [
                m
                for m in study_methods
                if m in methods
                and abs(lat - base_latency) < 1e-12
                and latency_seeds[task] == seeds[task]
            ]
            todo = [m for m in study_methods if m not in reuse]
            if todo:
                check_disjoint(tcfg, latency_seeds[task])
                jobs += with_latency(trial_jobs(tcfg, todo, latency_seeds[task]), lat)
    return Evaluation(
        cfg,
        methods,
        tasks,
        trials,
        task_cfgs,
        seeds,
        latency_seeds,
        latency_study,
        study_methods,
        study_latencies,
        _output_dir(cfg, tasks, out),
        jobs,
        workers,
        start,
        trained,
    )


def write_evaluation(plan: Evaluation, results: list[TrialResult]) -> dict:
    """Step 3 of an evaluation: the outputs of a plan's results (in plan.jobs order) in plan.out;
    returns the report."""
    ran = time.perf_counter()
    cfg, out, latency_study = plan.cfg, plan.out.resolve(), plan.latency_study
    study_methods = plan.study_methods
    d = cfg.deploy
    main = [t for t in results if t.study == "main"]
    latency_rows = []
    if (
        latency_study
    ):  # the study's own trials + main trials reused at the base latency (same seeds)
        latency_rows = [t for t in results if t.study == "latency"] + [
            t
            for t in main
            if t.method in study_methods
            and t.seed in plan.latency_seeds[t.task]
            and any(abs(t.additional_latency_s - x) < 1e-12 for x in plan.study_latencies)
        ]

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    _save_media(out, results)
    n_boot, conf, bseed = int(d.bootstrap_samples), float(d.confidence), int(d.bootstrap_seed)
    stats = statistics.method_statistics(main, n_boot, conf, bseed)
    paired = (
        statistics.paired_success_differences(main, "full", n_boot, conf, bseed)
        if "full" in plan.methods
        else {}
    )
    paired_force = (
        statistics.paired_peak_force_differences(main, "full", n_boot, conf, bseed)
        if "full" in plan.methods
        else {}
    )
    curves = latency_curves(latency_rows, n_boot, conf, bseed) if latency_study else {}
    made_traces = trace_plots(out, main, float(d.contact_threshold_n))
    files: dict = {"config": str(out / "config.yaml")}
    plot_paths = [v["path"] for v in made_traces.values()]
    if curves:
        names = ", ".join(map(tables.task_name, plan.tasks))
        lat_plot = plots.plot_latency(
            curves,
            out / "plots" / "latency_sensitivity.png",
            title=f"additional reference latency ({names})",
        )
        plot_paths.append(str(lat_plot))
    ages: dict = {}
    if latency_study:
        specs = {
            (m, task): policy_spec(tcfg, m)
            for task, tcfg in plan.task_cfgs.items()
            for m in study_methods
            if fdl_method(m).deploys == "stage3"
        }
        trained_ages = {
            (spec.label, task): trained_cache_age(spec.student_ckpt)
            for (_, task), spec in specs.items()
        }
        ages = cache_age_report(latency_rows, trained_ages)
        _write_json(out / "cache_age.json", ages)
        files["cache_age"] = str(out / "cache_age.json")
        plot_paths.append(str(plots.plot_cache_age(ages, out / "plots" / "cache_age.png")))
    md = {
        "success": tables.success_table(main),
        "interaction": tables.interaction_table(main),
        "ablation": tables.ablation_table(main),
        "generalization": tables.generalization_table(main),
        "paired": tables.paired_table(paired),
        "paired_force": tables.paired_table(paired_force, "peak_force"),
        "intervals": tables.interval_table(stats),
        "latency": tables.latency_table(latency_rows),
    }
    (out / "tables.md").write_text("\n\n".join(v for v in md.values() if v) + "\n")
    timing = {
        "train_s": round(plan.trained - plan.started, 3),
        "eval_s": round(ran - plan.trained, 3),
        "trials": len(results),
        "sim_s": round(sum(t.duration_s for t in results), 3),
        "trial_wall_s_mean": round(float(np.mean([t.wall_s for t in results])), 3)
        if results
        else None,
        "workers": plan.workers,
        "batch": int(d.batch),
        "runs": {
            task: run_costs(tcfg, list(dict.fromkeys(plan.methods + plan.study_methods)))
            for task, tcfg in plan.task_cfgs.items()
        },
    }
    extra = {
        "methods": plan.methods,
        "tasks": plan.tasks,
        "env_variant": env_variant(cfg),
        "trials_per_task": plan.trials,
        "seeds": plan.seeds,
        "latency_seeds": plan.latency_seeds if latency_study else {},
        "seed_split": str(d.seed_split),
        "seed_rule": (
            "deploy.seed_base + split offset (test 0, validation 50000) + 1000 * "
            "sim.TASKS.index(task) + trial, identical for every method"
        ),
    }
    files["trials_json"], files["trials_csv"] = map(str, write_trials(out, results, extra))
    summaries = {
        m: {task: summarize(rows) for (task,), rows in by_key(g, "task").items()}
        for (m,), g in by_key(main, "method").items()
    }
    files["tables"] = str(out / "tables.md")
    files["tensorboard"] = str(_tensorboard(out, stats, curves))
    files["summary"] = str(out / "summary.json")
    written = {out / p for t in results for p in (t.trace_path, t.video_path) if p} | {
        Path(p) for p in plot_paths
    }
    _remove_stale_media(out, written)
    timing["total_s"] = round(time.perf_counter() - plan.started, 3)
    report = {
        "out": str(out),
        **extra,
        "summaries": summaries,
        "statistics": stats,
        "paired_vs_full": paired,
        "paired_peak_force_vs_full": paired_force,
        "latency": curves,
        "cache_age": ages,
        "traces": made_traces,
        "plots": plot_paths,
        "files": files,
        "timing": timing,
        "environment": provenance.environment(int(d.batch)),
    }
    _write_json(out / "summary.json", provenance.portable(report, cfg.run.root))
    report["tables"] = md
    return report


def contact_summary(trace: dict, threshold_n: float, arm: int = 0) -> dict:
    """Contact events of a saved trace (its true contact force norm of `arm`)."""
    force = np.linalg.norm(np.asarray(trace["true_wrench"])[:, arm, :3], axis=-1)
    return contact_events(np.asarray(trace["time"]), force, threshold_n)


def print_report(report: dict, tables: tuple[str, ...] | None = None) -> None:
    """Print a report's tables (all non-empty ones, or those named), its plot paths
    and its directory."""
    for name, table in report["tables"].items():
        if table and (tables is None or name in tables):
            print(table)
            print()
    for path in report["plots"]:
        print(f"plot: {path}")
    print(f"written: {report['out']}")


def headline(report: dict) -> dict:
    """Per-method mean estimates across tasks: success_rate, peak_force_n, completion_s,
    peak_true_force_n."""
    mean = {m: entry["mean"] for m, entry in report["statistics"].items()}
    return {
        key: {m: v[key]["estimate"] if v[key] else None for m, v in mean.items()}
        for key in ("success_rate", "peak_force_n", "completion_s", "peak_true_force_n")
    }


def input_audit(report: dict) -> dict:
    """Per method, the largest physical wrench component (N, N*m) the student / teacher
    received over all trials.

    {"student_wrench_input_max_n": {method: float | None}, "teacher_wrench_input_max_n": {...}};
    None where that network received no wrench (no student, a force-agnostic or force-free teacher).
    """
    out = {}
    for key in ("student_wrench_input_max_n", "teacher_wrench_input_max_n"):
        out[key] = {}
        for m, per_task in report["summaries"].items():
            values = [s[key] for s in per_task.values() if s[key] is not None]
            out[key][m] = max(values) if values else None
    return out


def evaluate_success(cfg: DictConfig, trials: list[int], workers: int = 1) -> dict:
    """Simulator success of cfg's OWN stage-3 run, executed like ForceDelta (full),
    on evaluation trials.

    For runs whose run.variant is no method of docs/architecture.md sec. 6 (e.g. a sweep trial): the
    teacher comes from cfg's upstream runs, the student from runs/stage3/<cfg's run>. `trials` are
    indices into the evaluation seeds (eval_seeds), so they never overlap the training seeds. The
    run must be finished.
    """
    base = OmegaConf.merge(cfg, {"run": {"variant": "full"}})
    student = runs.checkpoint(cfg, "stage3", str(cfg.deploy.checkpoint))
    if not student.is_file():
        raise FileNotFoundError(
            f"{student} does not exist: train the run first (fdl train stage3 ...)"
        )
    # the teacher it was trained on
    mode = "zero_wrench" if cfg.targets.reference == "zero_wrench" else "agnostic"
    spec = dataclasses.replace(
        policy_spec(base, "full"),
        method=str(cfg.run.variant),
        student_ckpt=str(student),
        reference_mode=mode,
    )
    seeds = eval_seeds(cfg, trials=max(trials) + 1)
    chosen = [seeds[i] for i in trials]
    check_disjoint(cfg, chosen)
    agent = AgentConfig.from_run_config(cfg)
    jobs = [
        TrialJob(
            spec,
            agent,
            str(cfg.task.name),
            env_variant(cfg),
            int(seed),
            i,
            int(cfg.data.image_size),
        )
        for i, seed in enumerate(chosen)
    ]
    results = run_jobs(jobs, workers, progress=False, batch=int(cfg.deploy.batch))
    return {
        "success_rate": float(np.mean([r.success for r in results])),
        "seeds": chosen,
        "peak_force_n": [r.peak_force_n for r in results],
    }
