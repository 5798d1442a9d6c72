"""The paper's two evaluation studies beside the main comparison (Sec. IV), on top of
fdl.evaluate.evaluate.

    report = latency_study(cfg, tasks=["usb_insertion"], latencies=[0, 0.05, 0.1, 0.15, 0.2],
        trials=10)
    report["tables"]["latency"], report["latency"] (curves), plots/latency_sensitivity.png
    report = unseen_study(cfg, trials=10)      # Table V: report["tables"]["generalization"]

Latency (paper Fig. "latency sensitivity"). ForceDelta-VLA (full) and the direct Temporal Teacher on
the insertion tasks, with deploy.additional_latency_s added to every teacher query, at each latency
of the grid; success across the tasks and mean peak force over successful trials per latency;
cache_age.json and plots/cache_age.png compare, per latency, the cache ages of the executed student
corrections with the ones the student was trained on (fdl.evaluate.age_report). This is evaluate()'s
own latency study (latency_study=True, fdl.evaluate.LATENCY_METHODS): the main trials at the base
latency are reused for that grid point (same seeds), every other point runs its own paired trials.

Unseen objects (paper Table V). The models are trained on the training variant of
each task (task.variant,
`default`: the runs and datasets are the usual ones) and evaluated on the `unseen` env variant (a
narrower, deeper USB-C-like port; an upright can instead of the box) through deploy.env_variant,
which selects the env of evaluation only (fdl.evaluate.rollouts.env_variant) and is no training key.
Success is pooled across the tasks, peak force over the successful trials.

Both run their trials where `backend` says (None: this machine; fdl.evaluate.ray_backend: Ray
tasks), with the same results. Outputs (evaluate()'s layout) in
<run.root>/studies/<latency|unseen>/<tasks>-<env variant>-<profile>/ unless `out` is given.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from fdl import runs
from fdl.config import ConfigError
from fdl.evaluate import LATENCY_METHODS, check_tasks, evaluate
from fdl.evaluate.rollouts import Backend, env_variant
from fdl.experiments import LATENCY_TASKS, UNSEEN_TASKS

UNSEEN_VARIANT = "unseen"
UNSEEN_METHODS = ("full", "temporal_teacher", "implicit_rdp")  # the paper's Table V rows


def study_dir(cfg: DictConfig, study: str, tasks: list[str]) -> Path:
    name = f"{'+'.join(tasks)}-{env_variant(cfg)}-{cfg.run.profile}{runs.model_suffix(cfg)}"
    return Path(cfg.run.root) / "studies" / study / name


def latency_study(
    cfg: DictConfig,
    *,
    tasks: list[str] | None = None,
    methods: list[str] | None = None,
    latencies: list[float] | None = None,
    trials: int | None = None,
    workers: int = 1,
    out: str | Path | None = None,
    traces: int = 1,
    train: bool = True,
    progress: bool = True,
    backend: Backend | None = None,
) -> dict:
    """Success and peak force vs additional reference latency of `methods` (default
    fdl.evaluate.LATENCY_METHODS); evaluate()'s report."""
    tasks = check_tasks(cfg, list(tasks or LATENCY_TASKS))
    grid = [float(x) for x in (cfg.deploy.latency_study_s if latencies is None else latencies)]
    if not grid or any(not x >= 0.0 for x in grid):
        raise ValueError(f"latencies must be a non-empty list of seconds >= 0, got {grid}")
    grid = sorted(set(grid))
    out = study_dir(cfg, "latency", tasks) if out is None else out
    methods = list(methods or LATENCY_METHODS)
    return evaluate(
        cfg,
        methods,
        tasks=tasks,
        trials=trials,
        workers=workers,
        out=out,
        traces=traces,
        latency_study=True,
        latencies=grid,
        latency_trials=trials,
        latency_methods=methods,
        train=train,
        progress=progress,
        backend=backend,
    )


def unseen_config(cfg: DictConfig) -> DictConfig:
    """cfg evaluated on the unseen env variant (trained, as always, on task.variant)."""
    if str(cfg.task.variant) == UNSEEN_VARIANT:
        raise ConfigError(
            f"the unseen-object study trains on task.variant and evaluates on deploy.env_variant="
            f"{UNSEEN_VARIANT}; task.variant={UNSEEN_VARIANT} would train on the unseen objects"
        )
    if cfg.deploy.env_variant not in (None, UNSEEN_VARIANT):
        raise ConfigError(
            f"the unseen-object study sets deploy.env_variant={UNSEEN_VARIANT} itself, got "
            f"deploy.env_variant={cfg.deploy.env_variant}"
        )
    return OmegaConf.merge(cfg, {"deploy": {"env_variant": UNSEEN_VARIANT}})


def unseen_study(
    cfg: DictConfig,
    *,
    tasks: list[str] | None = None,
    methods: list[str] | None = None,
    trials: int | None = None,
    workers: int = 1,
    out: str | Path | None = None,
    traces: int = 1,
    train: bool = True,
    progress: bool = True,
    backend: Backend | None = None,
) -> dict:
    """Table V: the methods trained on task.variant, evaluated on the unseen objects;
    evaluate()'s report."""
    ucfg = unseen_config(cfg)
    # each needs the unseen variant; fails before anything trains
    tasks = check_tasks(ucfg, list(tasks or UNSEEN_TASKS))
    out = study_dir(ucfg, "unseen", tasks) if out is None else out
    return evaluate(
        ucfg,
        list(methods or UNSEEN_METHODS),
        tasks=tasks,
        trials=trials,
        workers=workers,
        out=out,
        traces=traces,
        train=train,
        progress=progress,
        backend=backend,
    )
