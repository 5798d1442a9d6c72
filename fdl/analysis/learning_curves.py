"""Where each stage's validation loss stops improving: read from the runs' TensorBoard logs.

    report = run(cfg)     # every finished stage of cfg's chain: curve, best step, plateau step

For each stage run, the monitored validation scalar (val/flow_loss for stages 1-2, val/loss for
stage 3) at every validation step, the step of its minimum, and the plateau step: the first
validation step whose loss is within `tolerance` (relative) of the minimum, the training length
after which more steps buy less than that. Read with TensorBoard's event reader from `<run>/tb`.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from fdl import runs
from fdl.runs import STAGES

MONITORED = {"stage1": "val/flow_loss", "stage2": "val/flow_loss", "stage3": "val/loss"}
TOLERANCE = 0.05


def curve(run_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of scalar `tag` in a run's TensorBoard logs, by step (last write wins)."""
    events = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    events.Reload()
    if tag not in events.Tags()["scalars"]:
        raise ValueError(f"{run_dir}/tb has no scalar {tag!r}: train the run first (fdl train)")
    return sorted({e.step: e.value for e in events.Scalars(tag)}.items())


def plateau(points: list[tuple[int, float]], tolerance: float = TOLERANCE) -> dict:
    """Best step and value, and the first step within `tolerance` (relative) of the best value."""
    best_step, best = min(points, key=lambda p: p[1])
    within = next(step for step, value in points if value <= best * (1.0 + tolerance))
    return {
        "best_step": best_step,
        "best": best,
        "plateau_step": within,
        "last_step": points[-1][0],
    }


def run(cfg: DictConfig, tolerance: float = TOLERANCE) -> dict:
    """The learning curves of cfg's finished stage runs (unfinished stages are left out)."""
    stages = {}
    for stage in STAGES:
        if not runs.finished(cfg, stage):
            continue
        directory = runs.run_dir(cfg, stage)
        points = curve(directory, MONITORED[stage])
        stages[stage] = {
            "run": str(directory),
            "tag": MONITORED[stage],
            "curve": points,
            **plateau(points, tolerance),
        }
    if not stages:
        raise FileNotFoundError(
            "no finished stage run for this config: train one first (fdl train)"
        )
    return {"task": str(cfg.task.name), "tolerance": tolerance, "stages": stages}
