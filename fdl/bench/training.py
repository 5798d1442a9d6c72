"""Training throughput on this machine against torch threads and data-loader workers
(`fdl bench training`).

On the small profile's usb_insertion data (collected if missing) a fresh module of each stage trains
as fdl.training configures it (cpu, 32-true, deterministic, real batches from the datamodule),
nothing written: after `warmup_steps` untimed steps, the wall time between the starts of consecutive
optimizer steps is taken for `steps` steps, so data loading (collation, the workers' hand-over)
counts with the forward, backward and optimizer step. samples/s = batch size / median step time.
Stage 3 needs a finished stage-2 run in run.root (its targets are extracted or read from the cache);
without one it is skipped. Each setting's figure is reported, the fastest named, and the configured
default's (trainer.threads, data.num_workers) given beside it.
"""

from __future__ import annotations

import logging
import os
import platform
import statistics
import time
import warnings

import lightning as L
import torch

from fdl import runs
from fdl.config import compose
from fdl.training import setup_stage, stage_module, upstream

BENCHED_STAGES = ("stage1", "stage3")
OVERLAYS = ("small", "tasks/usb_insertion")


class StepTimer(L.Callback):
    """perf_counter at the start of every training batch."""

    def __init__(self):
        self.starts: list[float] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.starts.append(time.perf_counter())


def _step_ms(stage: str, cfg, dm, warmup_steps: int, steps: int) -> float:
    """Median wall ms between consecutive step starts after the warmup, for a fresh
    module of `stage`."""
    L.seed_everything(0, verbose=False)
    timer = StepTimer()
    trainer = L.Trainer(
        max_steps=warmup_steps + steps + 1,
        max_epochs=-1,
        accelerator="cpu",
        devices=1,
        precision=cfg.trainer.precision,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        deterministic=True,
        callbacks=[timer],
    )
    trainer.fit(stage_module(stage, cfg, dm), datamodule=dm)
    starts = timer.starts[warmup_steps:]
    return 1000.0 * statistics.median(b - a for a, b in zip(starts, starts[1:], strict=False))


def measure(
    threads: list[int] | None = None,
    workers: list[int] | None = None,
    warmup_steps: int = 5,
    steps: int = 30,
    overrides: list[str] | None = None,
    **_,
) -> dict:
    """Per stage and (threads, loader workers): step ms and samples/s; the fastest and the
    default's at top level.

    Other keyword arguments of `fdl bench` (episodes, tasks, batch) do not apply and are ignored.
    """
    cpus = os.cpu_count() or 1
    threads = threads or sorted({1, cpus})
    workers = workers or [0, 1, 2]
    cfg = compose(list(OVERLAYS), list(overrides or []))
    default = (int(cfg.trainer.threads) or torch.get_num_threads(), int(cfg.data.num_workers))
    saved_threads = torch.get_num_threads()
    quiet = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
    levels = [lg.level for lg in quiet]
    per_stage: dict = {}
    try:
        for lg in quiet:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for stage in BENCHED_STAGES:
                before = upstream(stage, cfg)
                if before is not None and not runs.finished(cfg, before):
                    per_stage[stage] = {"skipped": f"no finished {before} run under {cfg.run.root}"}
                    continue
                dm, _ = setup_stage(stage, cfg)
                figures = {}
                for t, w in ((t, w) for t in threads for w in workers):
                    torch.set_num_threads(t)
                    dm.cfg.data.num_workers = w  # read when the loaders are built, at every fit
                    ms = _step_ms(stage, cfg, dm, warmup_steps, steps)
                    figures[f"threads{t}_workers{w}"] = {
                        "threads": t,
                        "workers": w,
                        "step_ms_median": round(ms, 2),
                        "samples_per_s": round(cfg.data.batch_size * 1000.0 / ms, 1),
                    }
                best = max(figures, key=lambda k: figures[k]["samples_per_s"])
                mine = figures.get(f"threads{default[0]}_workers{default[1]}")
                per_stage[stage] = {
                    "batch_size": int(cfg.data.batch_size),
                    "settings": figures,
                    "fastest": best,
                    "default": mine and f"threads{default[0]}_workers{default[1]}",
                }
    finally:
        torch.set_num_threads(saved_threads)
        for lg, level in zip(quiet, levels, strict=True):
            lg.setLevel(level)
    headline = {
        f"{s}_samples_per_s_{which}": per_stage[s]["settings"][per_stage[s][which]]["samples_per_s"]
        for s in per_stage
        if "settings" in per_stage[s]
        for which in ("fastest", "default")
        if per_stage[s][which]
    }
    return {
        "machine": f"{platform.processor() or platform.machine()}, {cpus} cores",
        "load_average_1min": os.getloadavg()[
            0
        ],  # other processes on the machine make the figures noisier
        "torch": torch.__version__,
        "profile": OVERLAYS[0],
        "stages": per_stage,
        **headline,
    }
