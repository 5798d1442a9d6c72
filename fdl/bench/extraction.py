"""Stage-2 target extraction speed and where its time goes (`fdl bench extraction --episodes N`).

On the small profile's usb_insertion run (the finished stage-2 teacher in run.root and its
demonstrations), the first N training episodes are extracted as stage 3 extracts them
(fdl.targets.extract.extract_episode, one torch thread, nothing written), under cProfile. Reported:
correction samples per second over the episodes, and the share of the wall time spent in each part
of extract_episode (the cumulative time of the teacher methods it calls; "rest" is everything else:
schedule sampling, state and wrench lookup, interpolation, alignment, demonstrations).
"""

from __future__ import annotations

import cProfile
import os
import platform
import pstats
import time

import torch

from fdl import runs
from fdl.bench.training import OVERLAYS
from fdl.config import compose
from fdl.data.datamodule import DemoDataModule
from fdl.stages.agnostic import load_teacher
from fdl.targets.extract import extract_episode

TEACHER_FILE = os.path.join("fdl", "models", "teacher.py")
# (part, method of fdl.models.temporal_teacher.TemporalTeacher): the teacher calls
# extract_episode makes
PARTS = (
    ("prefix encoding (images, instruction)", "encode_prefix"),
    ("reference chunks A_ref", "sample"),
    ("paired cond / ref sampling", "sample_pair"),
)


def _cumulative(stats: pstats.Stats, function: str) -> float:
    """Cumulative seconds spent in the teacher's `function` (none of them calls
    another of PARTS)."""
    return sum(
        entry[3]
        for (path, _, name), entry in stats.stats.items()
        if name == function and path.endswith(TEACHER_FILE)
    )


def measure(episodes: int = 3, **_) -> dict:
    """Samples/s and the time shares of extract_episode's parts; other `fdl bench`
    options are ignored."""
    cfg = compose(list(OVERLAYS), [])
    if not runs.finished(cfg, "stage2"):
        raise FileNotFoundError(
            f"no finished stage-2 run at {runs.run_dir(cfg, 'stage2')}: train it first "
            "(`fdl train stage2 small tasks/usb_insertion`)"
        )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        teacher = load_teacher(str(runs.checkpoint(cfg, "stage2"))).eval()
        dm = DemoDataModule(
            cfg, normalizer_state=teacher.normalizer.state_dict(), vocab=teacher.vocab
        )
        dm.prepare_data()
        dm.setup("fit")
        chosen = list(range(min(episodes, len(dm.train_episodes))))
        profiler, samples = cProfile.Profile(), 0
        start = time.perf_counter()
        profiler.enable()
        for j in chosen:
            shard = extract_episode(
                teacher, dm.episodes[dm.train_episodes[j]], dm.train_windows[j], cfg
            )
            samples += int(shard["time"].numel())
        profiler.disable()
        wall = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    stats = pstats.Stats(profiler)
    shares = {part: _cumulative(stats, fn) / wall for part, fn in PARTS}
    shares["rest"] = 1.0 - sum(shares.values())
    return {
        "machine": (
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one used"
        ),
        "load_average_1min": os.getloadavg()[0],
        "episodes": len(chosen),
        "samples": samples,
        "extraction_samples_per_s": round(samples / wall, 1),
        "seconds_per_episode": round(wall / len(chosen), 2),
        "time_share": {k: round(v, 3) for k, v in shares.items()},
        "flow_steps": int(cfg.flow.sample_steps),
    }
