"""Evaluation episodes in spawned worker processes: paired seeds, one fresh env per trial,
policies cached per worker.

    seeds = eval_seeds(cfg, "usb_insertion", 20)  # [100000 + 1000 * TASKS.index(task) + i], i < 20
    trials = run_trials(cfg, methods, seeds, workers=2, traces=1)   -> [TrialResult]
    # or: run_jobs(trial_jobs(cfg, methods, seeds, ...), workers, batch=cfg.deploy.batch)

Seeds. Trial i of a task runs initial-state seed deploy.seed_base + 1000 * TASKS.index(task) + i
(plus 50000 in the validation split, deploy.seed_split=validation: the seeds every choice is made
on) for EVERY method (paired evaluation: the same initial states, hidden physical parameters and
wrench-noise stream), and `check_disjoint` refuses seeds the task's training dataset used
(data.collect_seed = 0 upward, one per attempted episode: far below the default base 100000).

Workers. With workers > 1 the trials run in "spawn" processes (sim.recorder.ordered_map): each
builds its own env (its renderer lazily inside the worker), loads each method's checkpoints once (a
per-process cache keyed by the picklable PolicySpec) and uses one torch thread. Results come back in
job order and do not depend on the worker count (all runs on simulated time from the trial seed).

Batches. With batch > 1 (deploy.batch, default 16) each process runs a method's trials `batch` at a
time in lockstep, the networks batched across them (run_batch, fdl.deploy.loop.run_episodes). Jobs
of one method are grouped in job order (batch_groups), so the same command gives the same batches
and, on one machine and lock, the same trials. A batched network call rounds differently from
batch-1 calls, so a trial's outcome can differ from its outcome at batch = 1 (run_trial) or in
another batch: both sample the same distribution of outcomes (docs/reproducibility.md).

Backends. The units of work (a trial with batch = 1, a batch group otherwise) run in this process or
in spawned workers (local_stream, results in job order), or on a Backend: Ray tasks on a cluster or
a local Ray (fdl.evaluate.ray_backend), the same units, results in the order they finish. run_jobs
reports each result as it arrives (progress bar, on_result) and always returns them in job order.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Protocol

import torch
from omegaconf import DictConfig
from tqdm import tqdm

from fdl.data.datamodule import dataset_dir
from fdl.deploy.frames import on_demand_frames
from fdl.deploy.loop import (
    AgentConfig,
    EpisodeStart,
    run_episode,
    run_episodes,
    teacher_period_ticks,
)
from fdl.deploy.policy import Policy, PolicySpec, build_policy
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.specs import policy_spec
from sim import TASKS, EnvConfig, make_env  # sim sets MUJOCO_GL before mujoco is imported
from sim.dataset import Dataset, read_info
from sim.recorder import RecorderConfig, ordered_map

TASK_SEED_STRIDE = 1000
# where each split's seeds start beyond deploy.seed_base: far enough apart for every
# task's stride of seeds
SPLIT_OFFSETS = {"test": 0, "validation": 50_000}
VIDEO_CAMERA = "external"


@dataclass(frozen=True)
class TrialJob:
    """One trial: a method's policy, the loop settings, the env (task, variant, image
    size) and the seed."""

    spec: PolicySpec
    agent: AgentConfig
    task: str
    env_variant: str
    seed: int
    trial: int
    image_size: int
    trace: bool = False
    video: bool = False
    study: str = "main"
    approach_guard: bool = True  # deployed_approach_guard(cfg)


def eval_seeds(cfg: DictConfig, task: str | None = None, trials: int | None = None) -> list[int]:
    """The paired evaluation seeds of a task in split deploy.seed_split:
    deploy.seed_base + SPLIT_OFFSETS[split] + 1000 * TASKS.index(task) + i, i < trials. The test and
    validation sets never overlap (nor the training seeds: check_disjoint)."""
    task = task or cfg.task.name
    trials = int(cfg.deploy.trials if trials is None else trials)
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {list(TASKS)}")
    if not 1 <= trials <= TASK_SEED_STRIDE:
        raise ValueError(
            f"trials must be in [1, {TASK_SEED_STRIDE}] (seeds of different tasks must not "
            f"collide), got {trials}"
        )
    base = (
        int(cfg.deploy.seed_base)
        + SPLIT_OFFSETS[str(cfg.deploy.seed_split)]
        + TASK_SEED_STRIDE * TASKS.index(task)
    )
    return [base + i for i in range(trials)]


def check_disjoint(cfg: DictConfig, seeds: list[int]) -> None:
    """Refuse evaluation seeds that the training dataset of this task used (kept or
    failed episodes)."""
    used = set(
        range(int(cfg.data.collect_seed), int(cfg.data.collect_seed) + int(cfg.data.episodes))
    )
    path = dataset_dir(cfg)
    if (path / "dataset.json").is_file():
        used |= set(int(s) for s in Dataset(path).seeds) | set(
            int(s) for s in read_info(path).failed_seeds
        )
    clash = sorted(set(seeds) & used)
    if clash:
        raise ValueError(
            f"evaluation seeds {clash[:5]}{'...' if len(clash) > 5 else ''} were used to collect "
            f"the training data in {path}: raise deploy.seed_base (now {cfg.deploy.seed_base})"
        )


def env_variant(cfg: DictConfig) -> str:
    return str(cfg.deploy.env_variant if cfg.deploy.env_variant is not None else cfg.task.variant)


def deployed_approach_guard(cfg: DictConfig) -> bool:
    """Whether the evaluation's controller runs the approach guard: deploy.approach_guard, or (null)
    as the demonstrations were collected (data.approach_guard)."""
    guard = cfg.deploy.approach_guard
    return bool(cfg.data.approach_guard if guard is None else guard)


def trial_jobs(
    cfg: DictConfig,
    methods: list[str],
    seeds: list[int],
    *,
    additional_latency_s: float | None = None,
    traces: int = 0,
    videos: int = 0,
    study: str = "main",
) -> list[TrialJob]:
    """Jobs for every (seed, method), seed-major so methods progress together; the first
    `traces` / `videos` trials of each method record a per-tick trace / the
    external camera's frames."""
    if not methods:
        raise ValueError("no methods to evaluate")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods listed twice: {methods}")
    overrides = (
        {}
        if additional_latency_s is None
        else {"additional_latency_s": float(additional_latency_s)}
    )
    agent = AgentConfig.from_run_config(cfg, **overrides)
    specs = {m: policy_spec(cfg, m) for m in methods}
    variant = env_variant(cfg)
    return [
        TrialJob(
            specs[m],
            agent,
            str(cfg.task.name),
            variant,
            int(seed),
            i,
            int(cfg.data.image_size),
            trace=i < traces,
            video=i < videos,
            study=study,
            approach_guard=deployed_approach_guard(cfg),
        )
        for i, seed in enumerate(seeds)
        for m in methods
    ]


_POLICIES: dict[PolicySpec, Policy] = {}


def _policy(spec: PolicySpec) -> Policy:
    if spec not in _POLICIES:
        _POLICIES[spec] = build_policy(spec)
    return _POLICIES[spec]


def env_config(image_size: int, approach_guard: bool) -> EnvConfig:
    """The evaluation's env settings: cameras at the training image size, the
    approach guard on or off."""
    return RecorderConfig.with_image_size(image_size, approach_guard).env


def trial_env(job: TrialJob):
    """The trial's env (env_config), frames drawn only when read (fdl.deploy.frames)."""
    config = env_config(job.image_size, job.approach_guard)
    return on_demand_frames(
        make_env(job.task, variant=job.env_variant, seed=job.seed, cameras=True, config=config)
    )


def _trial_result(job: TrialJob, result, n_arms: int) -> TrialResult:
    return TrialResult(
        method=job.spec.label,
        task=job.task,
        env_variant=job.env_variant,
        n_arms=n_arms,
        seed=job.seed,
        trial=job.trial,
        additional_latency_s=job.agent.additional_latency_s,
        success=result.success,
        failed=result.failed,
        completion_s=result.completion_s,
        peak_force_n=result.peak_force_n,
        duration_s=result.duration_s,
        safety_stop=result.safety_stop,
        reference_queries=result.reference_queries,
        student_queries=result.student_queries,
        student_fraction=result.student_fraction,
        wall_s=result.wall_s,
        study=job.study,
        peak_true_force_n=result.peak_true_force_n,
        student_wrench_input_max_n=result.student_wrench_input_max_n,
        teacher_wrench_input_max_n=result.teacher_wrench_input_max_n,
        trace=result.trace,
        frames=result.frames,
        corrections_beyond_range=result.corrections_beyond_range,
        stale_reference_ticks=result.stale_reference_ticks,
        cache_ages=result.correction_cache_ages_s,
    )


def run_trial(job: TrialJob) -> TrialResult:
    """Worker: one episode of job.spec's method on a fresh env (cameras at the
    training image size)."""
    policy = _policy(job.spec)
    env = trial_env(job)
    try:
        result = run_episode(
            env,
            policy,
            job.agent,
            job.seed,
            trace=job.trace,
            video_camera=VIDEO_CAMERA if job.video else None,
        )
        n_arms = env.n_arms
    finally:
        env.close()
    return _trial_result(job, result, n_arms)


def run_batch(jobs: list[TrialJob], width: int) -> Iterator[tuple[int, TrialResult]]:
    """Trials of ONE policy spec, `width` at a time in lockstep (fdl.deploy.loop.run_episodes):
    (index, result) as they end."""
    spec = jobs[0].spec
    if any(job.spec != spec for job in jobs):
        raise ValueError("a lockstep batch runs one policy: group the jobs by spec")
    policy = _policy(spec)
    width = max(1, min(int(width), len(jobs)))
    n_arms: dict[int, int] = {}

    def start(i: int, job: TrialJob) -> EpisodeStart:
        def new_env():
            env = trial_env(job)
            n_arms[i] = env.n_arms
            return env

        return EpisodeStart(
            new_env,
            job.agent,
            job.seed,
            trace=job.trace,
            video_camera=VIDEO_CAMERA if job.video else None,
        )

    align = teacher_period_ticks(jobs[0].agent, spec.direct, policy.sampler)
    starts = (start(i, job) for i, job in enumerate(jobs))
    for i, result in run_episodes(policy, starts, width, align_ticks=align):
        yield i, _trial_result(jobs[i], result, n_arms.pop(i))


def run_trial_one_thread(job: TrialJob) -> TrialResult:
    """A worker's unit of work with batch = 1: one trial on one torch thread."""
    torch.set_num_threads(1)
    return run_trial(job)


def run_batch_one_thread(item: tuple[list[TrialJob], int]) -> list[tuple[int, TrialResult]]:
    """A worker's unit of work with batch > 1: one group of batch_groups, `width` at a time, on
    one torch thread."""
    torch.set_num_threads(1)
    return list(run_batch(*item))


def batch_groups(jobs: list[TrialJob], batch: int) -> list[list[int]]:
    """Indices of the jobs grouped for lockstep batches: one policy spec per group, in job order,
    each spec's jobs split into groups of `batch` (the last one shorter). The groups depend on the
    jobs and the batch width only, never on the worker count or the backend, so neither changes
    which trials share a batch."""
    by_spec: dict[PolicySpec, list[int]] = {}
    for i, job in enumerate(jobs):
        by_spec.setdefault(job.spec, []).append(i)
    groups = []
    for indices in by_spec.values():
        groups += [indices[k : k + batch] for k in range(0, len(indices), batch)]
    return groups


class Backend(Protocol):
    """Where the trials run besides this machine's processes
    (fdl.evaluate.ray_backend.RayBackend)."""

    def stream(self, jobs: list[TrialJob], batch: int) -> Iterator[tuple[int, TrialResult]]:
        """(job index, result) for every job, in the order the trials finish; the
        results are run_trial's."""


def local_stream(
    jobs: list[TrialJob], workers: int, batch: int
) -> Iterator[tuple[int, TrialResult]]:
    """(job index, result) in job order: this process (workers = 1) or spawned worker processes."""
    if batch == 1:
        with contextlib.closing(ordered_map(run_trial_one_thread, jobs, workers)) as stream:
            yield from enumerate(stream)
    elif workers == 1:  # in this process: results come out trial by trial
        torch.set_num_threads(1)
        for group in batch_groups(jobs, batch):
            for j, result in run_batch([jobs[i] for i in group], batch):
                yield group[j], result
    else:
        groups = batch_groups(jobs, batch)
        items = [([jobs[i] for i in group], batch) for group in groups]
        with contextlib.closing(ordered_map(run_batch_one_thread, items, workers)) as stream:
            for group, finished in zip(groups, stream, strict=True):
                for j, result in finished:
                    yield group[j], result


def run_jobs(
    jobs: list[TrialJob],
    workers: int = 1,
    progress: bool = True,
    batch: int = 1,
    backend: Backend | None = None,
    on_result: Callable[[int, TrialResult], None] | None = None,
) -> list[TrialResult]:
    """Run the jobs (results in job order) with a tqdm bar on stderr;
    `on_result(index, result)` as each one ends.

    batch > 1: the trials of each method run `batch` at a time in lockstep, the networks batched
    across them (run_batch); batch = 1: one trial at a time (run_trial). backend None: this process,
    or `workers` spawned worker processes; else the backend's (Ray tasks). The results depend on the
    batch width (batch_groups), not on the worker count or the backend.
    """
    if workers < 1 or batch < 1:
        raise ValueError(f"workers and batch must be >= 1, got {workers} and {batch}")
    threads = torch.get_num_threads()
    results: list[TrialResult | None] = [None] * len(jobs)
    stream = local_stream(jobs, workers, batch) if backend is None else backend.stream(jobs, batch)
    try:
        with (
            tqdm(
                total=len(jobs), desc="eval", unit="trial", file=sys.stderr, disable=not progress
            ) as bar,
            contextlib.closing(stream),
        ):
            for i, result in stream:
                results[i] = result
                bar.update(1)
                bar.set_postfix(method=result.method, seed=result.seed, ok=result.success)
                if on_result is not None:
                    on_result(i, result)
    finally:
        torch.set_num_threads(threads)
    return results


def run_trials(
    cfg: DictConfig,
    methods: list[str],
    seeds: list[int] | int | None = None,
    workers: int = 1,
    *,
    additional_latency_s: float | None = None,
    traces: int = 0,
    videos: int = 0,
    progress: bool = True,
    batch: int | None = None,
    backend: Backend | None = None,
) -> list[TrialResult]:
    """Evaluate `methods` on cfg's task for `seeds` (a list, a count of eval_seeds, or None:
    deploy.trials), `batch` trials in lockstep (None: deploy.batch), on `backend` (None: this
    machine; the results depend on neither).

    The methods' checkpoints must exist (fdl.evaluate.ensure_methods trains what is missing).
    """
    if seeds is None or isinstance(seeds, int):
        seeds = eval_seeds(cfg, trials=seeds)
    check_disjoint(cfg, list(seeds))
    jobs = trial_jobs(
        cfg,
        list(methods),
        list(seeds),
        additional_latency_s=additional_latency_s,
        traces=traces,
        videos=videos,
    )
    return run_jobs(
        jobs, workers, progress, int(cfg.deploy.batch if batch is None else batch), backend
    )


def with_latency(
    jobs: list[TrialJob], additional_latency_s: float, study: str = "latency"
) -> list[TrialJob]:
    """The same jobs with another additional reference latency (the latency-sensitivity study)."""
    return [
        replace(
            j,
            agent=replace(j.agent, additional_latency_s=float(additional_latency_s)),
            study=study,
            trace=False,
            video=False,
        )
        for j in jobs
    ]
