"""Expert episodes: the episode loop, recording into the dataset format, and parallel collection.

`record_episode` runs env + expert for one seed. `collect` fills a dataset directory with the
first N kept seeds (seed, seed+1, ...) using spawned worker processes; its result does not depend
on the worker count, and rerunning it resumes; a lock on the directory keeps a second collector out.
`evaluate_expert` runs the same loop without cameras or recording and reports success, peak contact
force and completion time. The peak contact force is the paper's: the peak of the low-pass filtered
estimated contact force (sim.wrench.ContactForceLowPass, as a real robot reports it); the peak of
the true contact force (every solver transient included) is reported beside it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fcntl
import itertools
import multiprocessing
import os
import socket
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim.controller import SafetyLimits
from sim.dataset import (
    ARM_STREAMS,
    HEADER,
    Dataset,
    DatasetInfo,
    Episode,
    commit_episode,
    episode_path,
    read_info,
    remove_partials,
    write_episode,
    write_info,
)
from sim.env import CONTROL_HZ, CameraConfig, EnvConfig, make_env
from sim.experts import make_expert
from sim.geometry import max_force_norm
from sim.tasks import make_task
from sim.wrench import ContactForceLowPass


@dataclass(frozen=True)
class RecorderConfig:
    """How episodes are run: the env settings (camera size), the success hold and an
    optional time limit."""

    env: EnvConfig = field(default_factory=EnvConfig)
    # keep recording this long after success so the settled state is recorded
    hold_success_s: float = 0.3
    time_limit_s: float | None = None  # None: the task's own time limit

    @classmethod
    def with_image_size(cls, size: int, approach_guard: bool = True, **kwargs) -> RecorderConfig:
        """Square camera images of `size` pixels, the controller's approach guard on or off."""
        return cls(
            env=EnvConfig(
                cameras=CameraConfig(height=size, width=size),
                limits=SafetyLimits(approach_guard=approach_guard),
            ),
            **kwargs,
        )


@dataclass
class EpisodeRecord:
    """The outcome of one episode; `episode` holds the recorded arrays (None when not recorded)."""

    seed: int
    success: bool
    duration_s: float  # simulated
    completion_s: float | None  # when the final, held success began
    peak_force_n: (
        float  # peak of the filtered estimated contact force norm over the episode and arms
    )
    peak_true_force_n: float  # peak norm of the true contact force over the episode and arms
    safety_stop: bool = False  # the safety reflex stopped the arm (Env.safety_stopped)
    episode: Episode | None = None


class _Buffers:
    """Per-tick rows of the dataset's streams, stacked into an Episode at the end."""

    def __init__(self, cameras: tuple[str, ...]):
        self.cameras = cameras
        self.frame_time: list[float] = []
        self.frames: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        self.time: list[float] = []
        self.rows: dict[str, dict[str, list[np.ndarray]]] = {
            g: {k: [] for k in s} for g, s in ARM_STREAMS.items()
        }
        self._proprio = [(k, self.rows["proprio"][k]) for k in ARM_STREAMS["proprio"]]
        self._estimated, self._true = self.rows["wrench"]["estimated"], self.rows["wrench"]["true"]
        action = self.rows["action"]
        self._pos, self._rot, self._gripper = action["pos"], action["rot"], action["gripper"]

    def add(self, obs: dict, true_wrench: np.ndarray, command) -> None:
        if "images" in obs:
            self.frame_time.append(obs["time"])
            for cam in self.cameras:
                self.frames[cam].append(obs["images"][cam])
        self.time.append(obs["time"])
        # Copies: experts may reuse (and later change) the arrays they hand over.
        for key, rows in self._proprio:
            rows.append(np.array(obs[key], np.float64))
        self._estimated.append(np.array(obs["wrench"], np.float64))
        self._true.append(np.array(true_wrench, np.float64))
        self._pos.append(np.array(command.pos, np.float64))
        self._rot.append(np.array(command.rot, np.float64))
        self._gripper.append(np.array(command.gripper, np.float64))

    def arrays(self) -> dict[str, dict[str, np.ndarray]]:
        time_ = np.array(self.time, np.float64)
        data = {
            "images": {
                "time": np.array(self.frame_time, np.float64),
                **{c: np.stack(f) for c, f in self.frames.items()},
            }
        }
        for group, rows in self.rows.items():
            data[group] = {"time": time_.copy(), **{k: np.stack(v) for k, v in rows.items()}}
        return data


def record_episode(
    task: str,
    variant: str = "default",
    seed: int = 0,
    blind: bool = False,
    cameras: bool = True,
    config: RecorderConfig | None = None,
    *,
    record: bool = True,
) -> EpisodeRecord:
    """Run the task's expert on `seed` until success held for `hold_success_s`,
    failure or the time limit.

    A success reached within the time limit is always followed by its hold, so a kept episode ends
    settled. With `record`, the observations, commands and frames go into `EpisodeRecord.episode`.
    A fresh env per episode keeps every seed independent of what ran before it in this process.
    """
    config = config or RecorderConfig()
    env = make_env(task, variant=variant, seed=seed, cameras=cameras, config=config.env)
    try:
        expert = make_expert(task, blind=blind, seed=seed)
        obs = env.reset(seed=seed)
        expert.reset(obs)
        limit = env.task.time_limit if config.time_limit_s is None else config.time_limit_s
        limit_ticks, hold_ticks = (
            round(limit * CONTROL_HZ),
            round(config.hold_success_s * CONTROL_HZ),
        )
        buffers = _Buffers(env.camera_names if cameras else ()) if record else None
        success_tick, peak, peak_true = None, 0.0, 0.0
        lowpass = ContactForceLowPass(env.n_arms, rate_hz=CONTROL_HZ)
        while True:
            true_wrench = env.true_contact_wrench()
            peak_true = max(peak_true, max_force_norm(true_wrench))
            peak = max(peak, float(lowpass.update(obs["wrench"]).max()))
            if success_tick is not None and env.tick - success_tick >= hold_ticks:
                break
            if env.failed() or (success_tick is None and env.tick >= limit_ticks):
                break
            command = expert.act(obs)
            if buffers is not None:
                buffers.add(obs, true_wrench, command)
            obs = env.step(command)
            success_tick = (
                (env.tick if success_tick is None else success_tick) if env.success() else None
            )
        success = success_tick is not None and not env.failed()
        episode = None
        if buffers is not None:
            episode = Episode(
                task=task,
                variant=variant,
                instruction=env.task.instruction,
                seed=seed,
                success=success,
                blind=blind,
                duration_s=env.time,
                n_arms=env.n_arms,
                params=env.params.flat(),
                safety=env.safety_report(),
                data=buffers.arrays(),
            )
        return EpisodeRecord(
            seed=seed,
            success=success,
            duration_s=env.time,
            completion_s=success_tick / CONTROL_HZ if success else None,
            peak_force_n=peak,
            peak_true_force_n=peak_true,
            safety_stop=env.safety_stopped(),
            episode=episode,
        )
    finally:
        env.close()


def ordered_map(fn: Callable, jobs: Iterable, workers: int) -> Iterator:
    """`fn(job)` for each job, yielded in job order. `jobs` may be endless; it is consumed lazily.

    With workers > 1 the calls run in "spawn" worker processes (each builds its own env and
    renderer) with a bounded look-ahead; closing the iterator early terminates the workers.
    """
    jobs = iter(jobs)
    if workers <= 1:
        yield from map(fn, jobs)
        return
    pool = multiprocessing.get_context("spawn").Pool(workers)
    try:
        pending = deque(pool.apply_async(fn, (job,)) for job in itertools.islice(jobs, 2 * workers))
        while pending:
            result = pending.popleft().get()
            pending.extend(pool.apply_async(fn, (job,)) for job in itertools.islice(jobs, 1))
            yield result
    finally:
        pool.terminate()
        pool.join()


@dataclass(frozen=True)
class _Job:
    task: str
    variant: str
    seed: int
    blind: bool
    config: RecorderConfig
    out: str | None = None  # collection: write kept episodes here as .partial files
    keep_failed: bool = False


def _collect_job(job: _Job) -> EpisodeRecord:
    """Worker: record one episode; a kept one is written under its .partial name for the
    parent to commit."""
    record = record_episode(
        job.task, job.variant, job.seed, job.blind, cameras=True, config=job.config
    )
    if record.success or job.keep_failed:
        write_episode(job.out, record.episode, commit=False)
    return dataclasses.replace(record, episode=None)


def _evaluate_job(job: _Job) -> EpisodeRecord:
    return record_episode(
        job.task, job.variant, job.seed, job.blind, cameras=False, config=job.config, record=False
    )


def dataset_info(
    task: str, variant: str, seed: int, keep_failed: bool, blind: bool, config: RecorderConfig
) -> DatasetInfo:
    """The header a collection with these settings writes (cameras and arms from the task's env)."""
    # compiles the model; renders nothing
    env = make_env(task, variant=variant, cameras=True, config=config.env)
    try:
        cam = config.env.cameras
        return DatasetInfo(
            task=task,
            variant=variant,
            instruction=env.task.instruction,
            n_arms=env.n_arms,
            cameras=env.camera_names,
            image_height=cam.height,
            image_width=cam.width,
            seed=seed,
            keep_failed=keep_failed,
            blind=blind,
            time_limit_s=env.task.time_limit
            if config.time_limit_s is None
            else config.time_limit_s,
            control_hz=CONTROL_HZ,
            image_hz=cam.rate_hz,
            approach_guard=config.env.limits.approach_guard,
        )
    finally:
        env.close()


LOCK = ".collect.lock"  # inside the dataset directory; flock-ed by the collector writing into it


@contextlib.contextmanager
def _collection_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive OS lock on the dataset directory `out` (created if
    missing) while collecting.

    The OS releases it when the process exits, however it exits. A second collector into the same
    directory fails at once with the holder's pid, host and start time (written into the lock
    file by the holder).
    """
    if out.exists() and not out.is_dir():
        raise ValueError(
            f"--out {out} is a file; a dataset is a directory, choose a new or empty one"
        )
    if out.is_dir() and not (out / HEADER).is_file() and any(p.name != LOCK for p in out.iterdir()):
        raise ValueError(
            f"{out} is not empty and holds no {HEADER}, so it is not a dataset to resume; "
            "choose a new or empty --out directory"
        )
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown holder"
            raise RuntimeError(
                f"{out} is being collected into by another process ({holder}); wait for it to "
                "finish (rerunning then resumes) or choose another --out"
            ) from None
        started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        os.ftruncate(fd, 0)
        os.pwrite(
            fd, f"pid {os.getpid()} on host {socket.gethostname()}, started {started}".encode(), 0
        )
        yield
    finally:
        os.close(fd)  # releases the lock


def _open_dataset(out: Path, wanted: DatasetInfo) -> DatasetInfo:
    """Create `out` with the header `wanted`, or check that the dataset already there has
    the same identity."""
    if (out / HEADER).is_file():
        info = read_info(out)
        differ = info.mismatches(wanted)
        if differ:
            raise ValueError(
                f"{out} already holds a dataset collected with other settings "
                f"({'; '.join(differ)}, on disk != this run); rerun with the original settings to "
                "resume, or use another --out"
            )
        return info
    write_info(out, wanted)
    return wanted


def _set_aside_unreadable(out: Path) -> None:
    """Rename episode files that cannot be read (truncated, corrupt) to <name>.unreadable, so they
    are re-collected."""
    dataset = Dataset(out)
    for i, seed in enumerate(dataset.seeds):
        try:
            dataset.load(i, images=False)
        except Exception as exc:  # noqa: BLE001 - h5py raises OSError, KeyError or ValueError on a damaged file
            path = episode_path(out, seed)
            path.rename(path.with_name(path.name + ".unreadable"))
            warnings.warn(
                f"{path} is unreadable ({exc}); moved it to {path.name}.unreadable, seed {seed} is "
                "collected again",
                stacklevel=3,
            )


def collect(
    task: str,
    episodes: int,
    out: str | Path,
    variant: str = "default",
    workers: int = 1,
    seed: int = 0,
    keep_failed: bool = False,
    blind: bool = False,
    progress: bool = True,
    config: RecorderConfig | None = None,
) -> dict:
    """Record expert episodes into the dataset directory `out` until it holds
    `episodes` kept episodes.

    Seeds seed, seed+1, ... are run by `workers` processes; results are committed in seed order, so
    the dataset is the first `episodes` kept seeds whatever the worker count (episodes that raced
    ahead are dropped). Only successful episodes are kept unless `keep_failed`; failed seeds are
    listed in dataset.json. Rerunning resumes: seeds on disk or listed as failed are not run again
    (a dataset that already holds enough episodes is left as it is). Returns a summary: task,
    variant, episodes (kept in the dataset), attempted (seeds decided in the dataset), success_rate
    (successful / attempted), sim_seconds (simulated time of the episodes this call
    decided) and wall_seconds.
    """
    if episodes < 1 or workers < 1:
        raise ValueError(
            f"episodes and workers must be positive, got episodes={episodes} workers={workers}"
        )
    start = time.perf_counter()
    config = config or RecorderConfig()
    out = Path(out)
    wanted = dataset_info(task, variant, seed, keep_failed, blind, config)
    with _collection_lock(out):
        info = _open_dataset(out, wanted)
        remove_partials(out)
        _set_aside_unreadable(out)
        on_disk = set(Dataset(out).seeds)
        kept, sim_s = len(on_disk), 0.0
        decided = on_disk | set(info.failed_seeds)
        jobs = (
            _Job(task, variant, s, blind, config, str(out), keep_failed)
            for s in itertools.count(seed)
            if s not in decided
        )
        try:
            if kept < episodes:
                bar = tqdm(
                    total=episodes,
                    initial=kept,
                    desc=f"collect {task}",
                    unit="ep",
                    file=sys.stderr,
                    disable=not progress,
                )
                with bar, contextlib.closing(ordered_map(_collect_job, jobs, workers)) as results:
                    for record in results:
                        sim_s += record.duration_s
                        if record.success or keep_failed:
                            commit_episode(out, record.seed)
                            kept += 1
                            bar.update(1)
                        else:
                            info.failed_seeds.append(record.seed)
                            write_info(out, info)
                        bar.set_postfix(seed=record.seed, failed=len(info.failed_seeds))
                        if kept >= episodes:
                            break
        finally:
            remove_partials(out)  # surplus episodes, and those of an interrupted run
        dataset = Dataset(out, task=task)
        successes = (
            sum(dataset.load(i, images=False).success for i in range(len(dataset)))
            if keep_failed
            else kept
        )
        attempted = len(dataset) + len(info.failed_seeds)
        return {
            "task": task,
            "variant": variant,
            "episodes": len(dataset),
            "attempted": attempted,
            "success_rate": successes / attempted if attempted else 0.0,
            "sim_seconds": round(sim_s, 3),
            "wall_seconds": round(time.perf_counter() - start, 3),
        }


def evaluate_expert(
    task: str,
    episodes: int,
    variant: str = "default",
    blind: bool = False,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    config: RecorderConfig | None = None,
) -> dict:
    """Run the expert on seeds seed .. seed+episodes-1 without cameras or recording.

    Returns task, variant, blind, episodes, success_rate, mean_peak_force_n (mean over episodes of
    the peak filtered estimated contact force norm, the paper's definition), mean_peak_true_force_n
    (the same for the true contact force) and mean_completion_s (over successful
    episodes; None if none).
    """
    if episodes < 1 or workers < 1:
        raise ValueError(
            f"episodes and workers must be positive, got episodes={episodes} workers={workers}"
        )
    config = config or RecorderConfig()
    make_task(task, variant)  # fail fast on an unknown task or variant, before any worker starts
    make_expert(task)
    jobs = [_Job(task, variant, s, blind, config) for s in range(seed, seed + episodes)]
    records = list(
        tqdm(
            ordered_map(_evaluate_job, jobs, workers),
            total=episodes,
            desc=f"expert {task}",
            unit="ep",
            file=sys.stderr,
            disable=not progress,
        )
    )
    done = [r.completion_s for r in records if r.success]
    return {
        "task": task,
        "variant": variant,
        "blind": blind,
        "episodes": episodes,
        "success_rate": len(done) / episodes,
        "mean_peak_force_n": float(np.mean([r.peak_force_n for r in records])),
        "mean_peak_true_force_n": float(np.mean([r.peak_true_force_n for r in records])),
        "mean_completion_s": float(np.mean(done)) if done else None,
    }
