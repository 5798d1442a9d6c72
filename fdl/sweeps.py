"""Optuna sweeps over stage-3 settings (beta, lambda_delay, ...): study files in sweeps/*.yaml.

    fdl sweep sweeps/beta_lambda.yaml smoke tasks/usb_insertion [key=value...] [--trials N]
              [--storage URL]
    summary = run_sweep("sweeps/beta_lambda.yaml", ["smoke", "tasks/usb_insertion"],
        ["run.root=/tmp/runs"])

A study file (see sweeps/beta_lambda.yaml; `load_spec` checks every key, a typo is an error naming
it) declares the objective, the search space over run-config keys, the sampler, the pruner, the
number of trials, the storage, base overlays/overrides and where the best overlay goes.

Each trial composes profile + task + the file's `base` + the command line's overlays/overrides + its
sampled values, under its own `run.variant` (`sweep-<name>-t<trial>`, prefixed by the base variant
when that is not `full`), and trains stage 3 through `fdl.training.ensure`: every trial has its own
stage-3 run directory and all share the upstream stage-1/2 runs and the extracted targets (trained
once, before the first trial). Objectives:
  val_loss     the stage-3 validation error in a form comparable across trials, `val/unexplained`:
               the mean over the student's outputs (force and delay heads) of the unexplained target
               variance 1 - FVE (val/fve_<output>, pooled uniformly over chunk steps). The training
               loss val/loss itself weighs the heads by lambda_delay and the steps by beta, the very
               values searched: minimising it would just pick the smallest lambda_delay. Trials are
               pruned on val/unexplained, reported at each validation at its training step.
  sim_success  simulator success rate on `sim_seeds` (trial indices into the validation split of the
               evaluation seeds, deploy.seed_split=validation) by
               `fdl.evaluate.evaluate_success(cfg, seeds)` (the deployment module); no pruning.
A pruned trial's run directory keeps config.yaml and checkpoints, gets `pruned.json` and never a
metrics.json, so nothing mistakes it for a finished run.

More: docs/training.md, "Sweeps: the study file and its trials".
"""

from __future__ import annotations

import copy
import difflib
import json
import os
import re
import socket
import sys
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import optuna
import yaml
from lightning.pytorch.trainer.states import TrainerFn
from omegaconf import DictConfig, OmegaConf
from optuna.trial import TrialState
from optuna_integration import PyTorchLightningPruningCallback

from fdl import runs
from fdl.config import ConfigError, compose
from fdl.config.schema import Config, rule_of
from fdl.training import NOT_COMPARED, ensure, stage_keys, upstream

OBJECTIVES = {
    "val_loss": "minimize",
    "sim_success": "maximize",
}  # each objective's only sensible direction
DISTRIBUTIONS = ("uniform", "log_uniform", "int_uniform", "categorical")
SAMPLERS = {"tpe": ("seed", "n_startup_trials", "multivariate"), "random": ("seed",)}
PRUNERS = {"median": ("n_startup_trials", "n_warmup_steps", "interval_steps"), "none": ()}
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
MONITOR = "val/unexplained"  # derived from val/fve_<output> (see unexplained)
FVE = re.compile(r"val/fve_([a-z]+)")  # overall FVE per output; per-step ones end in _step<j>
HEARTBEAT_S, GRACE_S, MAX_RETRY = 60, 180, 3


class SweepError(ConfigError):
    """A study file, or a study, that cannot be used as written."""


@dataclass(frozen=True)
class Param:
    """One searched run-config key, e.g. Param("distill.beta", "uniform", 0.05, 1.0)."""

    key: str
    distribution: str
    low: float | None = None
    high: float | None = None
    choices: tuple = ()


@dataclass(frozen=True)
class StudySpec:
    name: str
    direction: str
    objective: str
    n_trials: int
    space: tuple[Param, ...]
    storage: str | None = None
    sim_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    sampler: dict = field(default_factory=lambda: {"type": "tpe", "seed": 0})
    pruner: dict = field(default_factory=lambda: {"type": "median"})
    overlays: tuple[str, ...] = ()
    overrides: tuple[str, ...] = ()
    best_overlay: str | None = None
    source: str = "<study>"


# ---------------------------------------------------------------------------------------------- the
# study file

TOP_KEYS = {
    "name": str,
    "direction": str,
    "objective": str,
    "n_trials": int,
    "space": dict,
    "storage": (str, None),
    "sim_seeds": list,
    "sampler": dict,
    "pruner": dict,
    "base": dict,
    "best_overlay": (str, None),
}
REQUIRED = ("name", "direction", "objective", "n_trials", "space")


def _unknown(keys, valid, prefix: str, source: str) -> None:
    for key in keys:
        if key not in valid:
            close = difflib.get_close_matches(str(key), list(valid), n=1, cutoff=0.5)
            hint = (
                f"did you mean '{prefix}{close[0]}'?"
                if close
                else f"valid keys here: {sorted(valid)}"
            )
            raise SweepError(f"unknown key '{prefix}{key}' in {source}; {hint}")


def _typed(value, types, key: str, source: str):
    types = types if isinstance(types, tuple) else (types,)
    allowed = tuple(type(None) if t is None else t for t in types)
    numeric = float in allowed and isinstance(value, int)  # an integer is a fine float
    if (
        isinstance(value, bool)
        and bool not in allowed
        or not (isinstance(value, allowed) or numeric)
    ):
        names = "/".join("null" if t is None else t.__name__ for t in types)
        raise SweepError(f"wrong type for key '{key}' in {source}: expected {names}, got {value!r}")
    return float(value) if numeric and not isinstance(value, allowed) else value


def _flatten(node: dict, prefix: str = "") -> dict:
    """{dotted key: leaf value} of a nested mapping."""
    flat: dict = {}
    for k, v in node.items():
        flat.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return flat


def _schema_leaves() -> dict:
    return _flatten(OmegaConf.to_container(OmegaConf.structured(Config)))


def _param(key: str, raw, source: str, leaves: dict) -> Param:
    where = f"space.{key}"
    if key not in leaves:
        close = difflib.get_close_matches(key, list(leaves), n=1, cutoff=0.6)
        hint = (
            f"did you mean '{close[0]}'?"
            if close
            else "it must name a run-config key, e.g. distill.beta"
        )
        raise SweepError(f"unknown config key '{key}' in {where} of {source}; {hint}")
    if key == "run.variant":
        raise SweepError(
            f"{where} in {source}: run.variant names each trial's run and cannot be searched"
        )
    _typed(raw, dict, where, source)
    dist = raw.get("distribution")
    if dist not in DISTRIBUTIONS:
        raise SweepError(
            f"{where}.distribution in {source} must be one of {DISTRIBUTIONS}, got {dist!r}"
        )
    if dist == "categorical":
        _unknown(raw, ("distribution", "choices"), f"{where}.", source)
        choices = _typed(raw.get("choices"), list, f"{where}.choices", source)
        if not choices or any(isinstance(c, (dict, list)) for c in choices):
            raise SweepError(
                f"{where}.choices in {source} must be a non-empty list of plain values"
            )
        return Param(key, dist, choices=tuple(choices))
    _unknown(raw, ("distribution", "low", "high"), f"{where}.", source)
    for bound in ("low", "high"):
        if bound not in raw:
            raise SweepError(f"{where}.{bound} is missing in {source}")
    kind = int if dist == "int_uniform" else float
    low, high = (_typed(raw[b], kind, f"{where}.{b}", source) for b in ("low", "high"))
    default = leaves[key]
    if isinstance(default, bool) or not isinstance(default, kind):
        raise SweepError(
            f"{where} in {source}: {dist} gives {kind.__name__} values but '{key}' holds "
            f"{type(default).__name__} (default {default!r})"
        )
    if not low < high:
        raise SweepError(f"{where} in {source}: low ({low}) must be below high ({high})")
    if dist == "log_uniform" and low <= 0:
        raise SweepError(f"{where} in {source}: a log_uniform range needs low > 0, got {low}")
    # the schema's own rule of the key: a range leaving it could only give failed trials
    rule = rule_of(key)
    for end in (low, high) if rule is not None else ():
        if (problem := rule.problem(end)) is not None:
            raise SweepError(
                f"{where} in {source}: [{low}, {high}] leaves the valid values of {key} ({key} "
                f"{problem})"
            )
    return Param(key, dist, low=low, high=high)


def parse_spec(raw, source: str = "<study>") -> StudySpec:
    """Validate a study file's content (a mapping) into a StudySpec; any problem is a
    SweepError naming the key."""
    if not isinstance(raw, Mapping):
        raise SweepError(f"{source} must hold a mapping of study keys, got {type(raw).__name__}")
    _unknown(raw, TOP_KEYS, "", source)
    for key in REQUIRED:
        if key not in raw:
            raise SweepError(f"key '{key}' is missing in {source}")
    values = {k: _typed(v, TOP_KEYS[k], k, source) for k, v in raw.items()}
    name = values["name"]
    if not re.fullmatch(r"[A-Za-z0-9_.]+", name):
        raise SweepError(
            f"name in {source} must be letters, digits, '_' or '.' (it names files and runs), "
            f"got {name!r}"
        )
    objective, direction = values["objective"], values["direction"]
    if objective not in OBJECTIVES:
        raise SweepError(
            f"objective in {source} must be one of {sorted(OBJECTIVES)}, got {objective!r}"
        )
    if direction != OBJECTIVES[objective]:
        raise SweepError(
            f"direction in {source} must be {OBJECTIVES[objective]!r} for objective {objective!r}, "
            f"got {direction!r}"
        )
    if values["n_trials"] < 1:
        raise SweepError(f"n_trials in {source} must be at least 1, got {values['n_trials']}")
    leaves = _schema_leaves()
    if not values["space"]:
        raise SweepError(f"space in {source} is empty: name at least one run-config key to search")
    space = tuple(_param(str(k), v, source, leaves) for k, v in values["space"].items())
    seeds = values.get("sim_seeds", [0, 1, 2, 3, 4])
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
        raise SweepError(
            f"sim_seeds in {source} must be a non-empty list of integers, got {seeds!r}"
        )
    sampler = dict(values.get("sampler", {"type": "tpe", "seed": 0}))
    pruner = dict(values.get("pruner", {"type": "median"}))
    for section, table in (("sampler", SAMPLERS), ("pruner", PRUNERS)):
        conf = sampler if section == "sampler" else pruner
        if conf.get("type") not in table:
            raise SweepError(
                f"{section}.type in {source} must be one of {sorted(table)}, got "
                f"{conf.get('type')!r}"
            )
        _unknown(conf, ("type", *table[conf["type"]]), f"{section}.", source)
        for key, value in conf.items():
            if key == "multivariate":
                _typed(value, bool, f"{section}.{key}", source)
            elif key == "seed":
                _typed(value, (int, None), f"{section}.{key}", source)
            elif key != "type" and _typed(value, int, f"{section}.{key}", source) < 0:
                raise SweepError(f"{section}.{key} in {source} must be >= 0, got {value}")
    base = values.get("base", {})
    _unknown(base, ("overlays", "overrides"), "base.", source)
    overlays = _typed(base.get("overlays") or [], list, "base.overlays", source)
    overrides = _typed(base.get("overrides") or [], list, "base.overrides", source)
    if any(not isinstance(o, str) for o in overlays + overrides):
        raise SweepError(f"base.overlays and base.overrides in {source} must be lists of strings")
    for item in overrides:
        if "=" not in item:
            raise SweepError(f"base.overrides in {source}: {item!r} is not of the form key=value")
    _check_not_searched(overrides, space, f"base.overrides of {source}")
    return StudySpec(
        name=name,
        direction=direction,
        objective=objective,
        n_trials=values["n_trials"],
        space=space,
        storage=values.get("storage"),
        sim_seeds=tuple(seeds),
        sampler=sampler,
        pruner=pruner,
        overlays=tuple(overlays),
        overrides=tuple(overrides),
        best_overlay=values.get("best_overlay"),
        source=source,
    )


def load_spec(path: str | Path) -> StudySpec:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no study file {path}")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SweepError(f"{path} is not valid YAML: {err}") from None
    return parse_spec(raw, str(path))


def _check_not_searched(overrides, space, where: str) -> None:
    searched = {p.key for p in space}
    for item in overrides:
        if item.split("=", 1)[0].strip() in searched:
            raise SweepError(f"{where}: {item!r} sets a key the study searches; remove it")


# ----------------------------------------------------------------------------------------------
# trials and configs


def suggest(trial: optuna.Trial, space: tuple[Param, ...]) -> dict:
    """{config key: value} drawn by the trial (the Optuna parameter names are the config keys)."""
    values = {}
    for p in space:
        if p.distribution == "categorical":
            values[p.key] = trial.suggest_categorical(p.key, list(p.choices))
        elif p.distribution == "int_uniform":
            values[p.key] = trial.suggest_int(p.key, int(p.low), int(p.high))
        else:
            values[p.key] = trial.suggest_float(
                p.key, p.low, p.high, log=p.distribution == "log_uniform"
            )
    return values


def study_name(spec: StudySpec, cfg: DictConfig) -> str:
    """`<name>-<task>-<profile>`, plus the task variant, method variant and teacher
    where not the default."""
    extra = [
        v
        for v, default in (
            (cfg.task.variant, "default"),
            (cfg.run.variant, "full"),
            (cfg.run.teacher, "full"),
        )
        if v != default
    ]
    return "-".join([spec.name, cfg.task.name, cfg.run.profile, *extra])


def trial_variant(spec: StudySpec, base_variant: str, number: int) -> str:
    own = f"sweep-{spec.name}-t{number}"
    return own if base_variant == "full" else f"{base_variant}-{own}"


def trial_config(spec: StudySpec, overlays, overrides, values: dict, variant: str) -> DictConfig:
    """The run config of one trial: base.yaml <- spec base <- overlays <- overrides <-
    trial values, variant."""
    trial = [f"{k}={json.dumps(v) if isinstance(v, str) else v}" for k, v in values.items()]
    return compose(
        [*spec.overlays, *overlays], [*spec.overrides, *overrides, *trial, f"run.variant={variant}"]
    )


def sweep_dir(spec: StudySpec, cfg: DictConfig) -> Path:
    return Path(cfg.run.root) / "sweeps" / study_name(spec, cfg)


def default_storage(spec: StudySpec, cfg: DictConfig) -> str:
    return f"sqlite:///{(sweep_dir(spec, cfg) / 'study.db').resolve()}"


def identity(spec: StudySpec, cfg: DictConfig) -> dict:
    """What a study is about: objective, space and the config keys that define its trials' runs.

    Those are fdl.training's stage-3 run keys (plus deploy for sim_success), less the searched keys
    and the machine-local keys (fdl.training.NOT_COMPARED: data.root, worker counts).
    """
    prefixes = [*stage_keys("stage3"), *(["deploy"] if spec.objective == "sim_success" else [])]
    skip = {p.key for p in spec.space} | set(NOT_COMPARED)
    config = {
        k: v
        for k, v in _flatten(OmegaConf.to_container(cfg, resolve=True)).items()
        if k not in skip and any(k == p or k.startswith(f"{p}.") for p in prefixes)
    }
    out = {
        "objective": spec.objective,
        "direction": spec.direction,
        "space": [asdict(p) for p in spec.space],
        "config": config,
    }
    if spec.objective == "sim_success":
        out["sim_seeds"] = list(spec.sim_seeds)
    return json.loads(json.dumps(out))  # as the storage returns it (tuples -> lists)


def display_url(url: str) -> str:
    """A storage URL with its password hidden (it is printed and stored in files)."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - not an SQLAlchemy URL: show it as given
        return url


# ---------------------------------------------------------------------------------------------- the
# Optuna study


def make_sampler(spec: StudySpec, seed: int | None) -> optuna.samplers.BaseSampler:
    conf = spec.sampler
    if conf["type"] == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(
        seed=seed,
        n_startup_trials=conf.get("n_startup_trials", 10),
        multivariate=conf.get("multivariate", False),
    )


def make_pruner(spec: StudySpec) -> optuna.pruners.BasePruner:
    conf = spec.pruner
    if conf["type"] == "none":
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(
        n_startup_trials=conf.get("n_startup_trials", 5),
        n_warmup_steps=conf.get("n_warmup_steps", 0),
        interval_steps=conf.get("interval_steps", 1),
    )


def make_storage(url: str) -> optuna.storages.BaseStorage:
    """An RDB storage (SQLite, PostgreSQL, MySQL URL) with heartbeats: a killed trial is
    failed and retried."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retry = getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None)  # optuna >= 4.9
        if retry is not None:
            kw = {
                "heartbeat_stale_trial_callback": retry(
                    max_retry=MAX_RETRY, inherit_intermediate_values=True
                )
            }
        else:
            kw = {
                "failed_trial_callback": optuna.storages.RetryFailedTrialCallback(
                    max_retry=MAX_RETRY, inherit_intermediate_values=True
                )
            }
        return optuna.storages.RDBStorage(
            url, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S, **kw
        )


def open_study(
    spec: StudySpec,
    name: str,
    storage: str | optuna.storages.BaseStorage,
    about: dict | None = None,
    seed: int | None = None,
) -> optuna.Study:
    """Create or reopen (load_if_exists) the study; refuse to continue one that is
    about something else.

    The sampler's seed is `seed` (default: the file's sampler.seed) plus the number of trials
    already in the study, so a resumed study does not redraw the first trials' values.
    """
    seed = spec.sampler.get("seed") if seed is None else seed
    study = optuna.create_study(
        storage=storage,
        study_name=name,
        direction=spec.direction,
        load_if_exists=True,
        sampler=make_sampler(spec, seed),
        pruner=make_pruner(spec),
    )
    if about is not None:
        stored = study.user_attrs.get("fdl_identity")
        if stored is None:
            study.set_user_attr("fdl_identity", about)
        else:
            changed = [
                k
                for k in ("objective", "direction", "space", "sim_seeds")
                if stored.get(k) != about.get(k)
            ]
            old, new = stored.get("config", {}), about["config"]
            # keys only one schema has: not compared
            changed += sorted(k for k in set(old) & set(new) if old[k] != new[k])
            if changed:
                raise SweepError(
                    f"study {name!r} was created with different {changed}; use another study name "
                    "(the file's name), another storage or another run.root"
                )
    existing = len(study.trials)
    if existing and seed is not None:  # continue with a fresh random stream
        study = optuna.load_study(
            study_name=name,
            storage=storage,
            sampler=make_sampler(spec, seed + existing),
            pruner=make_pruner(spec),
        )
    return study


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def fail_dead_trials(study: optuna.Study) -> list[int]:
    """Fail the running trials whose holder process (user attr `holder`) on this host is gone, and
    hand each to the storage's stale-trial callback (the retry of make_storage), as Optuna's
    heartbeat does after its grace period; returns their numbers."""
    here, failed = socket.gethostname(), []
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        holder = trial.user_attrs.get("holder") or {}
        pid = holder.get("pid")
        if holder.get("host") == here and isinstance(pid, int) and pid > 0 and not _alive(pid):
            try:
                if study._storage.set_trial_state_values(
                    trial._trial_id, state=optuna.trial.TrialState.FAIL
                ):
                    failed.append(trial)
            except optuna.exceptions.UpdateFinishedTrialError:  # another process failed it first
                pass
    callback = getattr(study._storage, "get_heartbeat_stale_trial_callback", lambda: None)()
    for trial in failed:
        if callback is not None:
            callback(study, copy.deepcopy(study._storage.get_trial(trial._trial_id)))
    return [t.number for t in failed]


def finished_trials(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=FINISHED))


def original_number(trial: optuna.Trial) -> int:
    """The trial's number, or for a retry of a killed trial the number of the trial it retries."""
    frozen = next(t for t in trial.study.get_trials(deepcopy=False) if t.number == trial.number)
    retry = getattr(
        optuna.storages,
        "RetryHeartbeatStaleTrialCallback",
        optuna.storages.RetryFailedTrialCallback,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retried = retry.retried_trial_number(frozen)
    return trial.number if retried is None else int(retried)


def unexplained(metrics: Mapping) -> float:
    """Mean over the student's outputs of 1 - FVE: independent of the loss weights beta
    and lambda_delay."""
    values = [1.0 - float(v) for k, v in metrics.items() if FVE.fullmatch(k)]
    if not values:
        raise RuntimeError(
            f"no val/fve_<output> metric to compute {MONITOR} from; logged: {sorted(metrics)}"
        )
    return sum(values) / len(values)


def metric(metrics: Mapping, name: str) -> float:
    """A logged metric, or the derived val/unexplained."""
    if name == MONITOR:
        return unexplained(metrics)
    if name not in metrics:
        raise RuntimeError(f"the metric {name!r} is not logged; logged: {sorted(metrics)}")
    return float(metrics[name])


class StepPruningCallback(PyTorchLightningPruningCallback):
    """optuna_integration's Lightning pruning callback, reporting `monitor` at the training step.

    Stage 3 validates every `stage3.val_every_steps` training steps, several times per epoch or once
    in several epochs, so the base class's epoch as the step would drop or mis-align reports. Only
    validations inside `fit` report: train()'s closing `trainer.validate` must not prune a run that
    has finished. `monitor` is a logged metric or the derived val/unexplained; a missing one is an
    error (no silent run without pruning).
    """

    def __init__(self, trial: optuna.Trial, monitor: str = MONITOR):
        super().__init__(trial, monitor)
        self.pruned_at: tuple[int, float] | None = None

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking or trainer.state.fn != TrainerFn.FITTING:
            return
        if self.is_ddp_backend:  # the base class's DDP protocol (check_pruned after fit)
            return super().on_validation_end(trainer, pl_module)
        step, value = int(trainer.global_step), metric(trainer.callback_metrics, self.monitor)
        self._trial.report(value, step=step)
        if self._trial.should_prune():
            self.pruned_at = (step, value)
            raise optuna.TrialPruned(f"pruned at step {step} ({self.monitor} = {value:.6g})")


def success_rate(result) -> float:
    if isinstance(result, Mapping):
        if "success_rate" not in result:
            raise SweepError(
                "fdl.evaluate.evaluate_success returned a mapping without 'success_rate': "
                f"{sorted(result)}"
            )
        result = result["success_rate"]
    return float(result)


class Objective:
    """Train (or reuse) one trial's stage-3 run and return its objective value."""

    def __init__(
        self, spec: StudySpec, overlays=(), overrides=(), base_variant: str = "full", log=None
    ):
        self.spec, self.overlays, self.overrides, self.base_variant = (
            spec,
            list(overlays),
            list(overrides),
            base_variant,
        )
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))

    def __call__(self, trial: optuna.Trial) -> float:
        values = suggest(trial, self.spec.space)
        number = original_number(trial)
        trial.set_user_attr("holder", {"pid": os.getpid(), "host": socket.gethostname()})
        variant = trial_variant(self.spec, self.base_variant, number)
        cfg = trial_config(self.spec, self.overlays, self.overrides, values, variant)
        out = runs.run_dir(cfg, "stage3")
        trial.set_user_attr("run_dir", str(out))
        if number != trial.number:
            trial.set_user_attr("retry_of", number)
        self.log(f"sweep: trial {trial.number} {values} -> {out}")
        if self.spec.objective == "sim_success":
            from fdl.evaluate.pipeline import evaluate_success

            ensure("stage3", cfg)
            # on the validation seeds: a sweep is a choice, and no choice is made on the
            # test seeds of the tables
            validation = OmegaConf.merge(cfg, {"deploy": {"seed_split": "validation"}})
            return success_rate(evaluate_success(validation, list(self.spec.sim_seeds)))
        pruning = StepPruningCallback(trial, MONITOR)
        try:
            metrics = ensure("stage3", cfg, callbacks=[pruning])
            pruning.check_pruned()
        except optuna.TrialPruned:
            step, value = pruning.pruned_at or (None, None)
            runs.write_json_atomic(
                out / "pruned.json",
                {
                    "study": trial.study.study_name,
                    "trial": trial.number,
                    "monitor": MONITOR,
                    "step": step,
                    "value": value,
                },
            )
            raise
        if "val/loss" in metrics:  # for reference only: not comparable across trials
            trial.set_user_attr("val_loss_training_weights", float(metrics["val/loss"]))
        return metric(metrics, MONITOR)


# ----------------------------------------------------------------------------------------------
# results


def best_overlay(study: optuna.Study) -> tuple[optuna.trial.FrozenTrial, str]:
    """The best complete trial and its values as overlay YAML
    (`distill: {beta: ..., lambda_delay: ...}`)."""
    try:
        best = study.best_trial
    except ValueError:
        states = {s.name: len(study.get_trials(deepcopy=False, states=(s,))) for s in TrialState}
        raise SweepError(
            f"study {study.study_name!r} has no complete trial yet ({states}); nothing to write"
        ) from None
    layer = OmegaConf.create({})
    for key, value in best.params.items():
        OmegaConf.update(layer, key, value, force_add=True)
    return best, OmegaConf.to_yaml(layer)


def write_best_overlay(
    study: optuna.Study, path: Path, storage: str, usage: str = ""
) -> optuna.trial.FrozenTrial:
    best, body = best_overlay(study)
    header = (
        f"# Best trial of Optuna study {study.study_name} ({display_url(storage)}): trial "
        f"{best.number}, objective value {best.value:.6g}.\n# Run dir of that trial: "
        f"{best.user_attrs.get('run_dir', '?')}\n"
    )
    if usage:
        header += f"# {usage}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        f.write(header + body)
    os.replace(tmp, path)
    return best


def summary(
    study: optuna.Study,
    storage: str,
    overlay: Path,
    best: optuna.trial.FrozenTrial,
    spec: StudySpec,
) -> dict:
    states = {
        s.name.lower(): n
        for s in TrialState
        if (n := len(study.get_trials(deepcopy=False, states=(s,))))
    }
    return {
        "study": study.study_name,
        "objective": spec.objective,
        "direction": spec.direction,
        "best_params": best.params,
        "best_value": best.value,
        "best_trial": best.number,
        "best_run": best.user_attrs.get("run_dir"),
        "n_trials": len(study.trials),
        "states": states,
        "storage": display_url(storage),
        "best_overlay": str(overlay),
    }


def run_sweep(
    spec_path: str | Path,
    overlays=(),
    overrides=(),
    trials: int | None = None,
    storage: str | None = None,
    sampler_seed: int | None = None,
    log=None,
) -> dict:
    """Run (or continue) the study until it holds `trials` (default n_trials) finished trials;
    returns the summary."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    spec = load_spec(spec_path)
    if trials is not None and trials < 1:
        raise SweepError(f"--trials must be at least 1, got {trials}")
    _check_not_searched(overrides, spec.space, "the command line")
    base = compose([*spec.overlays, *overlays], [*spec.overrides, *overrides])
    target = spec.n_trials if trials is None else trials
    url = storage or spec.storage or default_storage(spec, base)
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    name = study_name(spec, base)
    study = open_study(spec, name, make_storage(url), identity(spec, base), seed=sampler_seed)
    dead = fail_dead_trials(study)
    if dead:
        log(f"sweep: trials {dead} were running in processes that are gone: failed, and retried")
    todo = target - finished_trials(study)
    log(
        f"sweep: study {name} in {display_url(url)}: {finished_trials(study)} finished trials, "
        f"{max(todo, 0)} to run"
    )
    if todo > 0:
        # the shared stage-1/2 runs, once, before the first trial
        ensure(upstream("stage3", base), base)
        objective = Objective(
            spec, [*overlays], [*overrides], base_variant=base.run.variant, log=log
        )
        study.optimize(
            objective,
            n_trials=todo,
            callbacks=[optuna.study.MaxTrialsCallback(target, states=FINISHED)],
        )
    path = Path(spec.best_overlay) if spec.best_overlay else sweep_dir(spec, base) / "best.yaml"
    usage = (
        f"Use: fdl train stage3 {' '.join([*spec.overlays, *overlays, str(path)])} run.variant=<a "
        "new name>"
    )
    best = write_best_overlay(study, path, url, usage)
    return summary(study, url, path, best, spec)
