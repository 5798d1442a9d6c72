"""Run directories: where each stage of a config writes, and what marks it finished.

    runs/<stage>/<task>-<task variant>-<profile>-<teacher or variant>/
        config.yaml       the fully resolved config of the run
        checkpoints/      last.ckpt (resume point) and best.ckpt (lowest validation loss)
        tb/               TensorBoard logs
        timing.json       the wall seconds the last training process spent (setup_s, train_s)
        metrics.json      final metrics; present, readable and finite, it marks the run finished

Stages 1 and 2 are named by the teacher family (so every stage-3 variant reuses one teacher);
later stages by the method variant. A stage-3 run trained on a widened schedule
(schedule.latency_extra_max_s = X > 0, fdl.data.schedule) is its own run,
`...-<variant>-extra<X in ms>ms`, beside the default one and on the same teacher, so
`fdl eval` / `fdl study latency` with that override train and deploy the covering student. A model
seed other than 0 (run.seed = N) names every stage's run `...-seedN`: a second seed of models is a
second chain from stage 1, beside the first; models of demonstrations collected without the approach
guard (data.approach_guard = false) are `...-unguarded` (evaluation and study directories
carry the same suffixes).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import socket
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from omegaconf import DictConfig

STAGES = ("stage1", "stage2", "stage3")  # teacher, force-agnostic mode, correction student
TEACHER_STAGES = STAGES[:2]


def model_suffix(cfg: DictConfig, stage: str = "stage3") -> str:
    """What distinguishes a chain of models beyond task, profile and method: `-extra<ms>ms` for a
    stage-3 run on a widened schedule, `-seed<N>` for model seed N != 0, `-unguarded` for
    demonstrations collected without the approach guard (data.approach_guard = false); "" for
    the default chain."""
    extra = float(cfg.schedule.latency_extra_max_s)
    widened = f"-extra{round(1000 * extra)}ms" if extra and stage not in TEACHER_STAGES else ""
    seed = int(cfg.run.seed)
    return (
        widened
        + (f"-seed{seed}" if seed else "")
        + ("" if cfg.data.approach_guard else "-unguarded")
    )


def run_name(cfg: DictConfig, stage: str) -> str:
    family = cfg.run.teacher if stage in TEACHER_STAGES else cfg.run.variant
    return (
        f"{cfg.task.name}-{cfg.task.variant}-{cfg.run.profile}-{family}{model_suffix(cfg, stage)}"
    )


def run_dir(cfg: DictConfig, stage: str) -> Path:
    return Path(cfg.run.root) / stage / run_name(cfg, stage)


def checkpoint(cfg: DictConfig, stage: str, which: str = "last") -> Path:
    return run_dir(cfg, stage) / "checkpoints" / f"{which}.ckpt"


def finished(cfg: DictConfig, stage: str) -> bool:
    """Whether the run wrote its final metrics; a RunError where metrics.json is corrupt or not
    finite (such a file never marks a run finished)."""
    if not (run_dir(cfg, stage) / "metrics.json").is_file():
        return False
    read_metrics(cfg, stage)
    return True


def write_json_atomic(path: Path, payload) -> None:
    """Write JSON via a temporary file in the same directory and os.replace (never a half file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


class RunError(ValueError):
    """A run directory whose files cannot be used as they are."""


@contextlib.contextmanager
def exclusive(lock: Path, what: str) -> Iterator[None]:
    """Hold an exclusive OS lock on the file `lock` (created, with its folder) for `what`
    (e.g. "training of DIR"), released however this process ends; a RunError naming the holder (pid,
    host, start) where another process holds it."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 512, 0).decode(errors="replace").strip() or "another process"
            raise RunError(f"another {what} is running ({holder}): wait for it to end") from None
        os.ftruncate(fd, 0)
        os.pwrite(
            fd,
            f"pid {os.getpid()} on {socket.gethostname()} since "
            f"{time.strftime('%Y-%m-%d %H:%M:%S')}".encode(),
            0,
        )
        yield
    finally:
        os.close(fd)


def read_metrics(cfg: DictConfig, stage: str) -> dict:
    path = run_dir(cfg, stage) / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunError(
            f"{path} is corrupt ({err}); remove it to finish the run again from its last.ckpt"
        ) from None
    if not isinstance(metrics, dict):
        raise RunError(
            f"{path} is corrupt (a JSON {type(metrics).__name__}, not an object); remove it to "
            "finish the run again from its last.ckpt"
        )
    bad = sorted(k for k, v in metrics.items() if isinstance(v, float) and not math.isfinite(v))
    if bad:
        raise RunError(
            f"{path} holds non-finite metrics ({', '.join(bad)}): the run did not finish; remove "
            "it to finish the run again from its last.ckpt"
        )
    return metrics
