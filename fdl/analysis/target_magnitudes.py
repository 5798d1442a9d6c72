"""Physical size of the stage-3 correction targets: the figures the executor's
clipping bounds come from.

    report = run(cfg)
        # the config's extracted targets (runs/targets/<key>/), train and validation episodes

For every correction sample and chunk step, the translation (mm) and rotation (deg) that the force
target dF, the delay target dD and their sum apply to the sample's reference pose, measured exactly
as the executor measures a correction before clipping it
(fdl.deploy.executor.CorrectionClip.magnitude), per arm.
Reported: median, 99th and 99.9th percentiles and maximum of each.
"""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from fdl import runs
from fdl.conventions.layout import pose_indices
from fdl.deploy.executor import CorrectionClip
from fdl.stages.agnostic import load_teacher
from fdl.targets.extract import cache_key
from fdl.training import upstream

PARTS = ("force", "delay", "total")
QUANTILES = (50.0, 99.0, 99.9, 100.0)


def magnitudes(
    shards: list[dict], clip: CorrectionClip
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """part -> (mm, deg), each (samples * K * A,), for dF, dD and dF + dD of the shards."""
    out = {part: ([], []) for part in PARTS}
    for shard in shards:
        ref = shard["reference"].double().flatten(0, 1)
        force, delay = (shard[k].double().flatten(0, 1) for k in ("force_target", "delay_target"))
        for part, x in zip(PARTS, (force, delay, force + delay), strict=True):
            for c, r in zip(x, ref, strict=True):
                mm, deg = clip.magnitude(c, r)
                out[part][0].append(mm.numpy())
                out[part][1].append(deg.numpy())
    return {part: (np.concatenate(mm), np.concatenate(deg)) for part, (mm, deg) in out.items()}


def run(cfg: DictConfig) -> dict:
    """Percentiles of the physical target magnitudes of this config's extracted targets
    (see the module doc)."""
    teacher_ckpt = runs.checkpoint(cfg, upstream("stage3", cfg))
    if not teacher_ckpt.is_file():
        raise FileNotFoundError(
            f"{teacher_ckpt} does not exist: train stage 3 of this config first "
            "(`fdl train stage3 ...`)"
        )
    key, _ = cache_key(cfg, teacher_ckpt)
    directory = Path(cfg.run.root) / "targets" / key
    files = sorted(glob.glob(str(directory / "episode_*.pt")))
    if not files:
        raise FileNotFoundError(
            f"no extracted targets in {directory}: train stage 3 of this config first"
        )
    normalizer = load_teacher(str(teacher_ckpt)).normalizer
    n_arms = normalizer.action_mean.numel() // 10
    index = torch.tensor(pose_indices(n_arms))
    clip = CorrectionClip(
        normalizer.action_mean.double()[index], normalizer.action_std.double()[index], n_arms
    )
    mags = magnitudes([torch.load(f, weights_only=True) for f in files], clip)

    def quantiles(v):
        names = ("p50", "p99", "p99.9", "max")
        return dict(zip(names, np.percentile(v, QUANTILES).tolist(), strict=True))

    return {
        "targets": str(directory),
        "episodes": len(files),
        "values": int(mags["force"][0].size),
        **{
            part: {"translation_mm": quantiles(mm), "rotation_deg": quantiles(deg)}
            for part, (mm, deg) in mags.items()
        },
    }
