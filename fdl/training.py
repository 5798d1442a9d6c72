"""The training entry point of every stage:
seed -> datamodule -> module -> callbacks -> trainer -> fit.

`ensure(stage, cfg)` trains whatever of the stage's upstream chain is not finished yet, reusing
finished runs, then the stage itself. A rerun of an interrupted stage resumes from its last.ckpt
(written every trainer.checkpoint_every_steps steps and after every validation) and ends exactly
where an uninterrupted run ends: the checkpoint carries the RNG states and the training loader's
position. A rerun of a finished stage is a no-op that returns its metrics.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import Checkpoint, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from fdl import runs
from fdl.checkpoints import RandomState, WeightsOnlyIO
from fdl.config import ConfigError, to_yaml
from fdl.config.schema import Config
from fdl.data.datamodule import DemoDataModule
from fdl.methods import CORE_ARCHITECTURE, network_package
from fdl.runs import STAGES
from fdl.stages.agnostic import AgnosticModule, load_teacher
from fdl.stages.recipe import weight_averaging
from fdl.stages.student import StudentModule
from fdl.stages.teacher import TeacherModule
from fdl.targets.corrections import CorrectionDataModule


def upstream(stage: str, cfg: DictConfig) -> str | None:
    """The stage whose checkpoint this one builds on (stage 3 on stage 1 for the
    zero_wrench_query ablation)."""
    if stage == "stage3":
        return "stage1" if cfg.targets.reference == "zero_wrench" else "stage2"
    return {"stage1": None, "stage2": "stage1"}[stage]


# What a run directory is compared on: the config keys that determine what a stage trains, i.e. the
# sections each stage reads (a stage also depends on its upstream's), minus NOT_COMPARED. Keys
# outside them never change the result: run.root (where runs live), run.profile and
# task.name/variant (they name the directory), trainer.accelerator, strategy, progress_bar,
# log_every_n_steps and threads (where, how visibly and how fast it runs; the number of processes,
# devices x num_nodes, is compared), trainer.checkpoint_every_steps (a resumed run equals an
# uninterrupted one) and deploy.* (evaluation only).
STAGE_SECTIONS = {
    "stage1": (
        "task",
        "data",
        "model",
        "flow",
        "stage1",
        "run.seed",
        "run.teacher",
        "trainer.devices",
        "trainer.num_nodes",
        "trainer.precision",
        "trainer.eval_batches",
    ),
    "stage2": ("adapter", "stage2"),
    "stage3": ("schedule", "targets", "student", "distill", "stage3", "run.variant"),
}
# Keys inside those sections that are machine-local: where the data lives and how
# many processes load it.
NOT_COMPARED = ("data.root", "data.collect_workers", "data.num_workers")


def _leaves(node, prefix: str) -> dict:
    """{dotted key: plain value} of every leaf under `prefix` (lists are leaves,
    tuples become lists)."""
    if isinstance(node, dict):
        return {
            k: v
            for name, child in node.items()
            for k, v in _leaves(child, f"{prefix}.{name}").items()
        }
    return {prefix: json.loads(json.dumps(node))}


def _compared(cfg: DictConfig, stage: str) -> dict:
    plain = OmegaConf.to_container(cfg, resolve=True)
    leaves = {}
    for key in stage_keys(stage):
        node = plain
        for part in key.split("."):
            node = node[part]
        leaves.update(_leaves(node, key))
    return {k: v for k, v in leaves.items() if k not in NOT_COMPARED}


def _run_config(path: Path) -> DictConfig:
    """The config a run directory was trained with: its compared sections (STAGE_SECTIONS), keys
    they predate taking their defaults; sections that never change a result (e.g. deploy) are not
    read, so a later change of their keys does not orphan a trained run."""
    try:
        saved = OmegaConf.load(path)
    except Exception as err:  # YAML errors, from several libraries
        raise ConfigError(
            f"{path} is corrupt, not a different config ({str(err).splitlines()[0]}): restore it "
            f"from a copy (the run's checkpoints are intact), or remove {path.parent} to retrain"
        ) from None
    if not isinstance(saved, DictConfig) or len(saved) == 0:
        raise ConfigError(
            f"{path} is empty or corrupt, not a different config: restore it from a copy (the "
            f"run's checkpoints are intact), or remove {path.parent} to retrain"
        )
    try:
        keys = [k for stage in STAGES for k in STAGE_SECTIONS[stage]]
        kept = OmegaConf.create()
        for key in keys:
            value = OmegaConf.select(saved, key)
            if value is not None:
                OmegaConf.update(kept, key, value, force_add=True)
        return OmegaConf.merge(OmegaConf.structured(Config), kept)
    except Exception as err:  # schema errors, from several libraries
        raise ConfigError(
            f"{path} no longer matches the schema ({str(err).splitlines()[0]}); "
            f"remove {path.parent} to retrain, or set run.root to train elsewhere"
        ) from None


def check_config(cfg: DictConfig, stage: str) -> None:
    """A run directory with a checkpoint belongs to one config: refuse to resume or
    reuse it under another.

    Only the keys that determine the result are compared (see NOT_COMPARED); a directory without a
    checkpoint (e.g. one whose setup failed) takes any config.
    """
    out = runs.run_dir(cfg, stage)
    if (
        not (runs.checkpoint(cfg, stage).is_file() or runs.finished(cfg, stage))
        or not (out / "config.yaml").is_file()
    ):
        return
    was, now = _compared(_run_config(out / "config.yaml"), stage), _compared(cfg, stage)
    changed = [
        f"{k}: {was.get(k)!r} (run) vs {now.get(k)!r} (now)"
        for k in sorted(set(was) | set(now))
        if was.get(k) != now.get(k)
    ]
    if changed:
        raise ConfigError(
            f"{out} was trained with a different config: {'; '.join(changed)}; remove that "
            "directory to retrain, or set run.root to train elsewhere"
        )


def stage_keys(stage: str) -> list[str]:
    """The config sections and keys a run of `stage` depends on: its own and those of the
    stages before it."""
    return [key for s in STAGES[: STAGES.index(stage) + 1] for key in STAGE_SECTIONS[s]]


def stage_module(stage: str, cfg: DictConfig, dm: DemoDataModule) -> L.LightningModule:
    """A fresh LightningModule of `stage` for the data of `dm` (set up)."""
    if stage == "stage1":
        # a method's own stage-1 network, or the temporal teacher
        owner = network_package(cfg.model.architecture)
        module = TeacherModule if owner is None else owner.TrainingModule
        return module(
            cfg,
            vocab=dm.tokenizer.vocab,
            n_arms=dm.n_arms,
            n_cameras=len(cfg.data.cameras),
            normalizer_state=dm.normalizer.state_dict(),
        )
    if stage == "stage2":
        return AgnosticModule(cfg, teacher_ckpt=str(runs.checkpoint(cfg, "stage1")))

    return StudentModule(
        cfg,
        n_arms=dm.n_arms,
        d_prefix=dm.teacher.model_cfg.d_model,
        normalizer_state=dm.normalizer.state_dict(),
        cache_ages=dm.train_set.tensors["cache_age"],
    )


def datamodule(stage: str, cfg: DictConfig) -> DemoDataModule:
    """The data of `stage` for cfg (stage 3: the paired targets, extracted by its upstream
    teacher)."""
    if stage == "stage1":
        owner = network_package(cfg.model.architecture)
        return DemoDataModule(cfg) if owner is None else owner.DataModule(cfg)

    ckpt = runs.checkpoint(cfg, upstream(stage, cfg))
    teacher = load_teacher(str(ckpt))
    if stage == "stage3":
        return CorrectionDataModule(cfg, teacher, ckpt)
    return DemoDataModule(
        cfg, normalizer_state=teacher.normalizer.state_dict(), vocab=teacher.vocab
    )


def _strategy(name: str) -> str:
    """Lightning's strategy name: DDP finds unused parameters, since every stage holds some its loss
    does not reach (stage 1 the agnostic adapter, stage 2 the frozen teacher's conditioned path)."""
    return {
        "ddp": "ddp_find_unused_parameters_true",
        "ddp_spawn": "ddp_spawn_find_unused_parameters_true",
    }.get(name, name)


def setup_stage(stage: str, cfg: DictConfig) -> tuple[DemoDataModule, L.LightningModule]:
    """The datamodule (data prepared and set up for fit) and the fresh module of `stage`; its
    upstream stage must be finished (its checkpoint is read)."""
    dm = datamodule(stage, cfg)
    dm.prepare_data()
    dm.setup("fit")
    return dm, stage_module(stage, cfg, dm)


class LastCheckpoint(Checkpoint):
    """Writes last.ckpt, the resume point: every `every` training steps (0: never between
    validations), after every validation and when training ends. Not on a step that validation
    follows (the save after it is the one to resume from, so a resume never skips a validation). A
    Checkpoint, so Lightning runs it after the best-checkpoint callback and the saved state includes
    that validation's best score."""

    def __init__(self, path: Path, every: int, val_every: int):
        self.path, self.every, self.val_every, self._saved = path, every, val_every, -1

    def _save(self, trainer) -> None:
        if trainer.global_step != self._saved and not trainer.sanity_checking:
            trainer.save_checkpoint(self.path, weights_only=False)  # the full resume state
            self._saved = trainer.global_step

    def on_train_batch_end(self, trainer, *args) -> None:
        step = trainer.global_step
        if self.every and step % self.every == 0 and step % self.val_every:
            self._save(trainer)

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.state.fn == "fit":
            self._save(trainer)

    def on_train_end(self, trainer, pl_module) -> None:
        self._save(trainer)


def train(stage: str, cfg: DictConfig, callbacks: list | None = None) -> dict:
    """Train one stage whose upstream is finished; returns its final metrics.
    `callbacks` join the Trainer's.

    config.yaml is written once the datamodule and the module are set up, so a failing setup leaves
    no run behind; metrics.json only when every metric is finite. One process trains a run directory
    at a time (a lock beside it, runs/<stage>/.<run>.lock; the other ranks of a data-parallel run
    train under rank 0's).
    """
    out = runs.run_dir(cfg, stage)
    check_config(cfg, stage)
    if runs.finished(cfg, stage):
        return runs.read_metrics(cfg, stage)
    if _global_rank() > 0:
        return _train(stage, cfg, out, callbacks)
    with runs.exclusive(out.parent / f".{out.name}.lock", f"training of {out}"):
        if runs.finished(cfg, stage):  # it finished between the check above and the lock
            return runs.read_metrics(cfg, stage)
        return _train(stage, cfg, out, callbacks)


def _global_rank() -> int:
    """This process's rank in a data-parallel run started by torchrun, SLURM or Lightning's
    launcher (else 0)."""
    for variable in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if variable in os.environ:
            return int(os.environ[variable])
    return 0


def _train(stage: str, cfg: DictConfig, out, callbacks: list | None) -> dict:
    L.seed_everything(cfg.run.seed, workers=True, verbose=False)
    if cfg.trainer.threads > 0:
        torch.set_num_threads(cfg.trainer.threads)
    started = time.perf_counter()
    dm, module = setup_stage(stage, cfg)  # the data (stage 3: its targets, extracted if missing)
    set_up = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(to_yaml(cfg))
    optim, last = cfg[stage], runs.checkpoint(cfg, stage)
    best = ModelCheckpoint(
        dirpath=last.parent,
        filename="best",
        monitor=module.monitor,
        mode="min",
        save_top_k=1,
        enable_version_counter=False,
    )
    resume_point = LastCheckpoint(last, cfg.trainer.checkpoint_every_steps, optim.val_every_steps)
    snapshots = (
        ModelCheckpoint(
            dirpath=last.parent,
            filename="step-{step}",
            auto_insert_metric_name=False,
            every_n_train_steps=int(cfg.trainer.snapshot_every_steps),
            save_top_k=-1,
            enable_version_counter=False,
        )
        if cfg.trainer.snapshot_every_steps > 0
        else None
    )
    trainer = L.Trainer(
        max_steps=optim.max_steps,
        max_epochs=-1,
        accelerator=cfg.trainer.accelerator,
        devices=cfg.trainer.devices,
        strategy=_strategy(cfg.trainer.strategy),
        num_nodes=cfg.trainer.num_nodes,
        # the ResumableLoader shards each epoch itself (fdl.data.loader)
        use_distributed_sampler=False,
        precision=cfg.trainer.precision,
        logger=TensorBoardLogger(str(out), name="tb", version=""),
        callbacks=[
            best,
            resume_point,
            RandomState(),
            LearningRateMonitor(logging_interval="step"),
            *filter(None, [snapshots, weight_averaging(optim)]),
            *(callbacks or []),
        ],
        plugins=[WeightsOnlyIO()],
        val_check_interval=optim.val_every_steps,
        check_val_every_n_epoch=None,  # every N global steps
        log_every_n_steps=cfg.trainer.log_every_n_steps,
        enable_progress_bar=cfg.trainer.progress_bar,
        deterministic=True,
        num_sanity_val_steps=0,
        enable_model_summary=False,
    )
    trainer.fit(module, datamodule=dm, ckpt_path=str(last) if last.is_file() else None)
    trainer.validate(module, datamodule=dm, ckpt_path=None, verbose=False)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    bad = sorted(k for k, v in metrics.items() if not math.isfinite(v))
    if bad:
        raise runs.RunError(
            f"{out} ended with non-finite metrics {bad}, so it is not marked finished; check the "
            f"data for NaN/inf and the learning rate, then remove {out} to retrain"
        )
    metrics.update(
        stage=stage,
        steps=int(trainer.global_step),
        train_episodes=len(dm.train_episodes),
        val_episodes=len(dm.val_episodes),
        train_samples=len(dm.train_set),
        val_samples=len(dm.val_set),
    )
    if (
        trainer.is_global_zero
    ):  # data-parallel: one writer (every rank holds the same synced figures)
        # wall seconds of this process (a resumed run: since it resumed), the tables' costs
        timing = {
            "setup_s": round(set_up - started, 1),
            "train_s": round(time.perf_counter() - set_up, 1),
        }
        runs.write_json_atomic(out / "timing.json", timing)
        runs.write_json_atomic(out / "metrics.json", metrics)
    return metrics


def ensure(stage: str, cfg: DictConfig, callbacks: list | None = None) -> dict:
    """Train the upstream chain of `stage` where unfinished, then `stage` (with `callbacks`);
    returns its metrics."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; choose one of {STAGES}")
    architecture = cfg.model.architecture
    if stage != "stage1" and architecture != CORE_ARCHITECTURE:
        raise ConfigError(
            f"model.architecture={architecture} trains in stage 1 alone (the policy is executed "
            f"directly); {stage} builds on the temporal teacher: drop baselines/{architecture}"
        )
    if upstream(stage, cfg) is not None:
        ensure(upstream(stage, cfg), cfg)
    return train(stage, cfg, callbacks)
