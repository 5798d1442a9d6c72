"""Teacher speed on one CPU thread: stage-1 training throughput and the deployed
reference-action latency.

For each profile (configs/profiles/<name>.yaml composed with fdl.config.compose) a fresh stage-1
TeacherModule (random weights, a fitted random normalizer) is measured on random batches in the
datamodule's contract (fdl.models.temporal_teacher.random_batch) at the profile's
batch and image size:

  train       a Lightning Trainer configured as fdl.training does (cpu, 32-true precision,
              deterministic, gradient clipping at stage1.grad_clip) fits on pre-built batches; each
              optimizer step (forward, backward, clip, AdamW and scheduler step; no data loading) is
              timed from on_train_batch_start to on_train_batch_end. samples/s = batch size / median
              step time after `warmup_steps` untimed steps.
  reference   at batch 1 in eval mode without autograd: encode_prefix + flow.sample_steps Euler
              steps of `sample` in mode agnostic (what deployment runs when the wrench is
              unavailable), median wall time over `passes` (>= 50) after `warmup_passes`.

torch runs on one thread (torch.set_num_threads(1)), restored afterwards, as are torch's
deterministic-algorithms flag and the global RNG state.
"""

from __future__ import annotations

import logging
import os
import platform
import statistics
import tempfile
import time
import warnings

import lightning as L
import torch

from fdl.config import compose
from fdl.conventions.normalizer import Normalizer
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import random_batch
from fdl.stages.teacher import TeacherModule

PROFILES = ("smoke", "small")
INSTRUCTION = "insert the usb plug into the port"  # the default task's (usb_insertion) instruction


def _normalizer_state(n_arms: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    norm = Normalizer(10 * n_arms, 10 * n_arms, 6 * n_arms)
    norm.fit(
        torch.randn(256, 10 * n_arms, generator=g),
        torch.randn(256, 10 * n_arms, generator=g) * 0.01,
        torch.randn(256, 6 * n_arms, generator=g),
    )
    return norm.state_dict()


def _module(cfg, n_arms: int):
    vocab = InstructionTokenizer.from_instructions([INSTRUCTION]).vocab
    return TeacherModule(
        cfg,
        vocab,
        n_arms=n_arms,
        n_cameras=len(cfg.data.cameras),
        normalizer_state=_normalizer_state(n_arms),
    )


def _batches(teacher, cfg, n: int, seed: int) -> list[dict[str, torch.Tensor]]:
    history = int(round(cfg.data.force_history_s * cfg.data.control_hz)) + 1
    return [
        random_batch(
            teacher,
            int(cfg.data.batch_size),
            image_size=int(cfg.data.image_size),
            history=history,
            generator=torch.Generator().manual_seed(seed + i),
        )
        for i in range(n)
    ]


def _train_step_seconds(cfg, n_arms: int, warmup_steps: int, steps: int) -> tuple[list[float], int]:
    """Wall seconds of each timed optimizer step of the stage-1 module, and its parameter count."""
    from torch.utils.data import DataLoader

    class StepTimer(L.Callback):
        def __init__(self):
            self.seconds: list[float] = []
            self._start = 0.0

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self._start = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.seconds.append(time.perf_counter() - self._start)

    module = _module(cfg, n_arms)
    n_params = sum(p.numel() for p in module.teacher.parameters())
    total = warmup_steps + steps
    # cycled: the data content does not matter
    data = _batches(module.teacher, cfg, min(total, 4), seed=1)
    timer = StepTimer()
    with tempfile.TemporaryDirectory() as tmp:
        trainer = L.Trainer(
            max_steps=total,
            max_epochs=-1,
            accelerator="cpu",
            devices=1,
            precision="32-true",
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            num_sanity_val_steps=0,
            limit_val_batches=0,
            deterministic=True,
            callbacks=[timer],
            default_root_dir=tmp,
        )
        trainer.fit(module, DataLoader(data, batch_size=None))
    return timer.seconds[warmup_steps:], n_params


@torch.no_grad()
def _reference_seconds(
    cfg, n_arms: int, warmup_passes: int, passes: int
) -> tuple[list[float], list[float]]:
    """Wall seconds of encode_prefix and of encode_prefix + agnostic sampling at batch
    1, per timed pass."""
    teacher = _module(cfg, n_arms).teacher.eval()
    batch = _batches(teacher, cfg, 1, seed=0)[0]
    batch = {k: v[:1] for k, v in batch.items()}
    eps = torch.randn(
        1, teacher.horizon, teacher.action_dim, generator=torch.Generator().manual_seed(0)
    )
    prefix_s, total_s = [], []
    for i in range(warmup_passes + passes):
        start = time.perf_counter()
        prefix = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
        mid = time.perf_counter()
        chunk = teacher.sample(prefix, batch["state"], None, eps, "agnostic")
        end = time.perf_counter()
        if i >= warmup_passes:
            prefix_s.append(mid - start)
            total_s.append(end - start)
    if not bool(torch.isfinite(chunk).all()):
        raise RuntimeError("the reference chunk is not finite")
    return prefix_s, total_s


def _profile(
    name: str, n_arms: int, warmup_steps: int, steps: int, warmup_passes: int, passes: int
) -> dict:
    cfg = compose([name])
    step_s, n_params = _train_step_seconds(cfg, n_arms, warmup_steps, steps)
    prefix_s, reference_s = _reference_seconds(cfg, n_arms, warmup_passes, passes)
    step = statistics.median(step_s)
    ms = lambda xs, q: 1000.0 * statistics.quantiles(xs, n=10)[q] if len(xs) > 1 else 1000.0 * xs[0]  # noqa: E731
    return {
        "batch_size": int(cfg.data.batch_size),
        "image_size": int(cfg.data.image_size),
        "horizon": int(cfg.model.horizon),
        "d_model": int(cfg.model.d_model),
        "parameters": int(n_params),
        "sample_steps": int(cfg.flow.sample_steps),
        "n_arms": n_arms,
        "train_steps_timed": len(step_s),
        "train_step_ms_median": 1000.0 * step,
        "train_samples_per_s": int(cfg.data.batch_size) / step,
        "reference_passes": len(reference_s),
        "reference_ms_median": 1000.0 * statistics.median(reference_s),
        "reference_ms_p90": ms(reference_s, 8),
        "prefix_ms_median": 1000.0 * statistics.median(prefix_s),
    }


def measure(
    profiles: list[str] | tuple[str, ...] | None = None,
    warmup_steps: int = 3,
    steps: int = 20,
    warmup_passes: int = 10,
    passes: int = 100,
    n_arms: int = 1,
    **_,
) -> dict:
    """Per-profile figures plus the small profile's train_samples_per_s and
    reference_ms_median at top level.

    Other keyword arguments of `fdl bench` (episodes, tasks) do not apply and are ignored.
    """
    profiles = list(profiles or PROFILES)
    if steps < 1 or passes < 50:
        raise ValueError(f"need steps >= 1 and passes >= 50, got {steps} and {passes}")
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    rng, cublas = (
        torch.get_rng_state(),
        os.environ.get("CUBLAS_WORKSPACE_CONFIG"),
    )  # Trainer(deterministic) sets both
    quiet = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
    levels = [lg.level for lg in quiet]
    torch.set_num_threads(1)
    try:
        for lg in quiet:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.manual_seed(0)
            per_profile = {
                name: _profile(name, n_arms, warmup_steps, steps, warmup_passes, passes)
                for name in profiles
            }
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
        torch.set_rng_state(rng)
        if cublas is None:
            os.environ.pop("CUBLAS_WORKSPACE_CONFIG", None)
        else:
            os.environ["CUBLAS_WORKSPACE_CONFIG"] = cublas
        for lg, level in zip(quiet, levels, strict=True):
            lg.setLevel(level)
    headline = per_profile.get("small", per_profile[profiles[-1]])
    return {
        "machine": (
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one used"
        ),
        "threads": 1,
        "load_average_1min": os.getloadavg()[
            0
        ],  # other processes on the machine make the figures noisier
        "torch": torch.__version__,
        "profiles": per_profile,
        "headline_profile": "small" if "small" in per_profile else profiles[-1],
        "train_samples_per_s": headline["train_samples_per_s"],
        "reference_ms_median": headline["reference_ms_median"],
    }
