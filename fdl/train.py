"""The training entry point of every stage: seed -> datamodule -> module -> callbacks -> trainer -> fit.

`ensure(stage, cfg)` trains whatever of the stage's upstream chain is not finished yet, reusing
finished runs, then the stage itself. A rerun of an interrupted stage resumes from its last.ckpt;
a rerun of a finished stage is a no-op that returns its metrics.
"""

from __future__ import annotations

import json

import lightning as L
import torch
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import Container, DictConfig, OmegaConf

from fdl import runs
from fdl.config import ConfigError, to_yaml
from fdl.data.datamodule import DemoDataModule

STAGES = ("stage1", "stage2", "stage3")


def upstream(stage: str, cfg: DictConfig) -> str | None:
    """The stage whose checkpoint this one builds on (stage 3 on stage 1 for the zero_wrench_query ablation)."""
    if stage == "stage3":
        return "stage1" if cfg.targets.reference == "zero_wrench" else "stage2"
    return {"stage1": None, "stage2": "stage1"}[stage]


def _plain(node):
    """A config value as plain JSON data (tuples -> lists), so a config read back from YAML compares equal."""
    if isinstance(node, Container):
        node = OmegaConf.to_container(node, resolve=True)
    return json.loads(json.dumps(node))


def check_config(cfg: DictConfig, stage: str) -> None:
    """A run directory belongs to one config: refuse to resume or reuse it under another."""
    path = runs.run_dir(cfg, stage) / "config.yaml"
    if path.is_file():
        old = OmegaConf.load(path)
        changed = [k for k in stage_keys(stage) if _plain(OmegaConf.select(old, k)) != _plain(OmegaConf.select(cfg, k))]
        if changed:
            raise ConfigError(f"{runs.run_dir(cfg, stage)} was trained with different {changed}; remove that "
                              "directory to retrain, or set run.root to train elsewhere")


def stage_keys(stage: str) -> list[str]:
    """The config keys a run of `stage` depends on (its own and its upstream's)."""
    keys = ["task", "data", "model", "flow", "stage1", "run.seed", "run.teacher"]
    if stage != "stage1":
        keys += ["adapter", "stage2"]
    if stage == "stage3":
        keys += ["schedule", "targets", "student", "distill", "stage3", "run.variant"]
    return keys


def _module(stage: str, cfg: DictConfig, dm: DemoDataModule):
    if stage == "stage1":
        from fdl.stages.stage1 import TeacherModule

        return TeacherModule(cfg, vocab=dm.tokenizer.vocab, n_arms=dm.n_arms, n_cameras=len(cfg.data.cameras),
                             normalizer_state=dm.normalizer.state_dict())
    if stage == "stage2":
        from fdl.stages.stage2 import AgnosticModule

        return AgnosticModule(cfg, teacher_ckpt=str(runs.checkpoint(cfg, "stage1")))
    from fdl.stages.stage3 import StudentModule

    return StudentModule(cfg, n_arms=dm.n_arms, d_prefix=dm.teacher.model_cfg.d_model,
                         normalizer_state=dm.normalizer.state_dict())


def _datamodule(stage: str, cfg: DictConfig) -> DemoDataModule:
    if stage == "stage1":
        return DemoDataModule(cfg)
    from fdl.stages.stage2 import load_teacher

    ckpt = runs.checkpoint(cfg, upstream(stage, cfg))
    teacher = load_teacher(str(ckpt))
    if stage == "stage3":
        from fdl.data.corrections import CorrectionDataModule

        return CorrectionDataModule(cfg, teacher, ckpt)
    return DemoDataModule(cfg, normalizer_state=teacher.normalizer.state_dict(), vocab=teacher.vocab)


def train(stage: str, cfg: DictConfig, callbacks: list | None = None) -> dict:
    """Train one stage whose upstream is finished; returns its final metrics. `callbacks` join the Trainer's."""
    out = runs.run_dir(cfg, stage)
    if runs.finished(cfg, stage):
        check_config(cfg, stage)
        return runs.read_metrics(cfg, stage)
    check_config(cfg, stage)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(to_yaml(cfg))
    L.seed_everything(cfg.run.seed, workers=True, verbose=False)
    if cfg.trainer.threads > 0:
        torch.set_num_threads(cfg.trainer.threads)
    dm = _datamodule(stage, cfg)
    dm.prepare_data()
    dm.setup("fit")
    module = _module(stage, cfg, dm)
    optim = cfg[stage]
    checkpoints = ModelCheckpoint(dirpath=out / "checkpoints", filename="best", monitor=module.monitor, mode="min",
                                  save_top_k=1, save_last=True, enable_version_counter=False)
    trainer = L.Trainer(
        max_steps=optim.max_steps, max_epochs=-1, accelerator=cfg.trainer.accelerator, devices=cfg.trainer.devices,
        precision=cfg.trainer.precision, logger=TensorBoardLogger(str(out), name="tb", version=""),
        callbacks=[checkpoints, LearningRateMonitor(logging_interval="step"), *(callbacks or [])],
        val_check_interval=optim.val_every_steps, check_val_every_n_epoch=None,  # every N global steps
        log_every_n_steps=cfg.trainer.log_every_n_steps, enable_progress_bar=cfg.trainer.progress_bar,
        deterministic=True, num_sanity_val_steps=0, enable_model_summary=False,
    )
    last = runs.checkpoint(cfg, stage)
    trainer.fit(module, datamodule=dm, ckpt_path=str(last) if last.is_file() else None)
    trainer.validate(module, datamodule=dm, ckpt_path=None, verbose=False)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    metrics.update(stage=stage, steps=int(trainer.global_step), train_episodes=len(dm.train_episodes),
                   val_episodes=len(dm.val_episodes), train_samples=len(dm.train_set), val_samples=len(dm.val_set))
    runs.write_json_atomic(out / "metrics.json", metrics)
    return metrics


def ensure(stage: str, cfg: DictConfig, callbacks: list | None = None) -> dict:
    """Train the upstream chain of `stage` where unfinished, then `stage` (with `callbacks`); returns its metrics."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; choose one of {STAGES}")
    if upstream(stage, cfg) is not None:
        ensure(upstream(stage, cfg), cfg)
    return train(stage, cfg, callbacks)
