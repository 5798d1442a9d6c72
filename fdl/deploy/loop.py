"""The agent loop of asynchronous deployment: a policy drives a simulator env at the control
rate on SIMULATED time.

    policy = build_policy(fdl.evaluate.specs.policy_spec(cfg, "full"))   # any method of fdl.methods
    agent = AgentConfig.from_run_config(cfg)  # latencies, rates, episode end (the `deploy` section)
    env = make_env(task, cameras=True,
        config=RecorderConfig.with_image_size(cfg.data.image_size).env)
    result = run_episode(env, policy, agent, seed=100000, trace=True) -> EpisodeResult
        result.success, result.peak_force_n, result.peak_true_force_n, result.completion_s,
        result.trace ...
    for i, result in run_episodes(policy, [EpisodeStart(make_env_fn, agent, seed), ...], width=8):
        ...

Batches. run_episodes steps `width` envs in lockstep in one process: on every tick the teacher
queries that start on it run as one network call, and so do the student queries. A batched call
rounds differently from a batch-1 call, so an episode of a batch follows run_episode's to float
rounding, and a contact rollout can then diverge from it; the same episodes in the same batches give
the same results on one machine and lock (tests/test_agent.py, docs/reproducibility.md). Both drive
the same per-env tick logic (_Episode); each env keeps its own executor (Policy.replica),
renderer, clocks and seeds.

Its clock and rules (time, teacher queries and their latency, a sampler's own period and
re-generations, student queries, the input audit, cache ages, the command and the episode end):
docs/evaluation.md, "The agent loop".
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from omegaconf import DictConfig

from fdl.config.schema import DataConfig, DeployConfig, rule_of
from fdl.conventions.timing import TIME_EPS
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.executor import commands
from fdl.deploy.inputs import reference_noise
from fdl.deploy.policy import Policy
from fdl.deploy.trace import Trace, source_code
from sim import Command as SimCommand
from sim.wrench import ContactForceLowPass

_RATES = ("control_hz", "image_hz")  # AgentConfig fields from the `data` section
PLAIN = ChunkSampler()  # the plain sampler of a policy that names none
_JITTER_STREAM = 7  # SeedSequence spawn key of the per-trial latency jitter


@dataclass(frozen=True)
class AgentConfig:
    """Rates, simulated latencies and the episode end of the loop (seconds);
    validated at construction.

    The fields are keys of the run config's `deploy` section (the rates: `data`) with the schema's
    defaults and rules (fdl.config.schema.rule_of); the one rule of their own: student_hz
    divides control_hz."""

    control_hz: float = DataConfig.control_hz
    image_hz: float = DataConfig.image_hz
    # teacher forward pass (paper: 189.7 ms)
    reference_latency_s: float = DeployConfig.reference_latency_s
    # the direct baselines' (None: reference_latency_s)
    direct_latency_s: float | None = DeployConfig.direct_latency_s
    # std of a normal jitter per teacher query, clipped at >= 0
    latency_jitter_s: float = DeployConfig.latency_jitter_s
    # added to every teacher query (latency study)
    additional_latency_s: float = DeployConfig.additional_latency_s
    # minimum time between teacher query starts
    reference_period_s: float = DeployConfig.reference_period_s
    # student query rate; control_hz / student_hz must be an integer
    student_hz: float = DeployConfig.student_hz
    # student forward pass (paper: 2.43 ms)
    student_latency_s: float = DeployConfig.student_latency_s
    hold_success_s: float = DeployConfig.hold_success_s
    time_limit_s: float | None = DeployConfig.time_limit_s  # None: the task's own limit

    def __post_init__(self):
        for f in fields(self):  # each value by its key's rule in the schema
            key = f"{'data' if f.name in _RATES else 'deploy'}.{f.name}"
            if (problem := rule_of(key).problem(getattr(self, f.name))) is not None:
                raise ValueError(f"{key} {problem}, got {getattr(self, f.name)}")
        ratio = self.control_hz / self.student_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"deploy.student_hz={self.student_hz} must divide the control rate "
                f"{self.control_hz} (a student query starts on a control tick)"
            )

    @property
    def student_every(self) -> int:
        """Control ticks between student query starts."""
        return int(round(self.control_hz / self.student_hz))

    def teacher_latency_s(self, direct: bool, factor: float = 1.0) -> float:
        """Nominal latency of one teacher query (before jitter), additional latency included;
        `factor` scales the forward pass (Policy.latency_factor: real-time chunking's
        guided sampling)."""
        base = (
            self.direct_latency_s
            if direct and self.direct_latency_s is not None
            else self.reference_latency_s
        )
        return base * factor + self.additional_latency_s

    @classmethod
    def from_run_config(cls, cfg: DictConfig, **overrides) -> AgentConfig:
        """From a run config: rates from `data`, latencies and the episode end from `deploy`
        (same key names)."""
        values = {
            f.name: cfg.data[f.name] if f.name in _RATES else cfg.deploy[f.name]
            for f in fields(cls)
        }
        values = {k: None if v is None else float(v) for k, v in values.items()}
        return cls(**{**values, **overrides})


@dataclass
class EpisodeResult:
    """One evaluated episode. `trace` (when asked): per-tick arrays, see `run_episode`."""

    method: str
    seed: int
    success: bool
    failed: bool  # the task failed or the physics diverged
    completion_s: float | None  # when the final, held success began
    # peak of the filtered estimated contact force norm (ContactForceLowPass), max over arms
    peak_force_n: float
    duration_s: float  # simulated
    safety_stop: bool  # the simulator's safety reflex stopped the arm (a failed episode)
    reference_queries: int  # teacher (chunk) queries
    student_queries: int
    student_fraction: float  # fraction of ticks commanded by a student result
    wall_s: float  # evaluating machine, for information only
    # peak norm of the true contact force over the episode and arms
    peak_true_force_n: float = math.nan
    # Policy.input_max (None: the network got no wrench)
    student_wrench_input_max_n: float | None = None
    teacher_wrench_input_max_n: float | None = None
    # student-commanded ticks whose query was older than the trained ages
    corrections_beyond_range: int = 0
    stale_reference_ticks: int = 0  # ticks deploy.stale_reference replaced such a correction
    # (ticks commanded by a student,)
    correction_cache_ages_s: np.ndarray | None = field(default=None, repr=False)
    trace: dict[str, np.ndarray] | None = None
    frames: list[np.ndarray] | None = field(default=None, repr=False)
    regenerations: int = 0  # chunk re-generations (implicit_rdp)

    def row(self) -> dict:
        """The scalar fields (JSON/CSV friendly)."""
        return {
            k: getattr(self, k)
            for k in (
                "method",
                "seed",
                "success",
                "failed",
                "completion_s",
                "peak_force_n",
                "duration_s",
                "safety_stop",
                "reference_queries",
                "student_queries",
                "student_fraction",
                "wall_s",
                "peak_true_force_n",
                "student_wrench_input_max_n",
                "teacher_wrench_input_max_n",
                "corrections_beyond_range",
                "stale_reference_ticks",
            )
        }


class _TeacherClock:
    """When serial teacher queries (and re-generations) start and become ready (see the module doc),
    with the trial's seeded jitter."""

    def __init__(self, config: AgentConfig, direct: bool, seed: int, sampler: ChunkSampler = PLAIN):
        # a sampler with its own latency scales the reference latency, never direct_latency_s
        self.config = config
        self.latency = config.teacher_latency_s(
            direct and not sampler.own_latency, sampler.latency_factor
        )
        self.regen_every = sampler.regen_every_ticks
        self.period = (
            config.reference_period_s if sampler.chunk_period_s is None else sampler.chunk_period_s
        )
        self.jitter = np.random.default_rng(
            np.random.SeedSequence([int(seed)], spawn_key=(_JITTER_STREAM,))
        )
        self.last_start, self.ready, self.count, self.regenerations = -math.inf, -math.inf, 0, 0
        self.start_times: dict[int, float] = {}  # reference id -> t_k

    def due(self, t: float, obs: dict) -> bool:
        return (
            "images" in obs
            and self.ready <= t + TIME_EPS
            and t - self.last_start >= self.period - TIME_EPS
        )

    def regeneration_due(self, t: float, tick: int) -> bool:
        """A re-generation may start: a re-generating policy, a chunk started, its tick,
        the process free."""
        every = self.regen_every
        return (
            every is not None
            and self.count > 0
            and tick % every == 0
            and self.ready <= t + TIME_EPS
        )

    def start(self, t: float, regeneration: bool = False) -> float:
        """A query (or a re-generation) starts at t: count it and return its ready time."""
        latency = self.latency
        if self.config.latency_jitter_s > 0:
            latency = max(
                0.0, latency + float(self.jitter.normal(0.0, self.config.latency_jitter_s))
            )
        self.ready = t + latency
        if regeneration:
            self.regenerations += 1
        else:
            self.last_start = t
            self.count += 1
        return self.ready


class ContactPeaks:
    """Peak contact forces over the observed ticks: the filtered estimate
    (ContactForceLowPass) and the truth."""

    def __init__(self, n_arms: int, rate_hz: float):
        self.lowpass = ContactForceLowPass(n_arms, rate_hz=rate_hz)
        self.filtered, self.true = 0.0, 0.0

    def update(self, wrench, true_wrench: np.ndarray) -> np.ndarray:
        """One tick's estimated (A, 6) and true (A, 6) wrench -> the filtered force
        norm per arm (A,)."""
        self.true = max(self.true, float(np.linalg.norm(true_wrench[:, :3], axis=1).max()))
        filtered = self.lowpass.update(wrench)
        self.filtered = max(self.filtered, float(filtered.max()))
        return filtered


def hold_command(obs: dict) -> SimCommand:
    """Hold the observed pose (gripper clipped to [0, 1])."""
    return SimCommand(
        np.asarray(obs["tcp_pos"], float).copy(),
        np.asarray(obs["tcp_rot"], float).copy(),
        np.clip(np.asarray(obs["gripper"], float), 0.0, 1.0).copy(),
    )


def sim_command(cmd) -> SimCommand:
    """An executor Command (fdl.deploy.executor) as the sim.Command the robot receives (gripper
    clipped to [0, 1])."""
    return SimCommand(
        cmd.pos.numpy().copy(),
        cmd.rot.numpy().copy(),
        np.clip(cmd.gripper.numpy(), 0.0, 1.0).copy(),
    )


class EpisodeEnd:
    """When an episode ends, like sim.recorder's expert episodes: success held for hold_success_s
    (success; the completion time is when the held success began), failure (the task failed or the
    physics diverged) or the time limit, on the env's control ticks (0, 1, ...)."""

    def __init__(self, env, config: AgentConfig):
        limit = env.task.time_limit if config.time_limit_s is None else config.time_limit_s
        self.env, self.hz = env, config.control_hz
        self.limit_ticks, self.hold_ticks = (
            round(limit * self.hz),
            round(config.hold_success_s * self.hz),
        )
        self.success_tick: int | None = None

    def over(self, tick: int) -> bool:
        """At the start of control tick `tick` (before the command): whether the
        episode has ended."""
        if self.success_tick is not None and tick - self.success_tick >= self.hold_ticks:
            return True
        return bool(self.env.failed()) or (self.success_tick is None and tick >= self.limit_ticks)

    def stepped(self, tick: int) -> None:
        """The env has stepped to control tick `tick`: a success begins, holds or is lost."""
        self.success_tick = (
            (tick if self.success_tick is None else self.success_tick)
            if self.env.success()
            else None
        )

    def outcome(self) -> tuple[bool, bool, float | None]:
        """(success, failed, completion_s) of the episode so far."""
        failed = bool(self.env.failed())
        success = self.success_tick is not None and not failed
        return success, failed, self.success_tick / self.hz if success else None


class _Episode:
    """One episode's per-tick logic (the timeline of the module doc), shared by
    run_episode and run_episodes.

    A tick: observe() (False: the episode has ended) -> teacher_query() -> submit(reference) when a
    query started -> student_query() -> complete(result) when a query started -> act(); result() at
    the end. The networks are evaluated by the caller between these steps, for one env (run_episode)
    or for a lockstep batch (run_episodes).
    """

    def __init__(
        self,
        env,
        policy: Policy,
        config: AgentConfig,
        seed: int,
        trace: bool = False,
        video_camera: str | None = None,
    ):
        self.wall_start, self.hz = time.perf_counter(), config.control_hz
        self.env, self.policy, self.config, self.seed = env, policy, config, seed
        self.obs = env.reset(seed=seed)
        policy.reset(seed)
        self.executor, self.history = policy.executor, policy.history()
        self.end = EpisodeEnd(env, config)
        self.teacher = _TeacherClock(config, policy.direct, seed, policy.sampler)
        self.peaks, self.hold = ContactPeaks(policy.n_arms, self.hz), hold_command(self.obs)
        self.recorder = Trace(self.executor) if trace else None
        self.video_camera = video_camera
        self.frames = [] if video_camera is not None else None
        self.n_student = self.student_ticks = self.tick = self.beyond_ticks = self.stale_ticks = 0
        self.ages: list[float] = []  # cache age of every executed student correction
        self.student_ready = -math.inf
        self.t, self.true_wrench, self.filtered = 0.0, None, None
        self._reference_ready, self._query = math.nan, None

    def observe(self) -> bool:
        """The start of a tick: peaks, the episode end, the clock, the wrench
        history, the video frame."""
        obs, env, hz, tick = self.obs, self.env, self.hz, self.tick
        self.true_wrench = np.asarray(env.true_contact_wrench(), float)
        self.filtered = self.peaks.update(obs["wrench"], self.true_wrench)
        if self.end.over(tick):
            return False
        t = self.t = float(obs["time"])
        if abs(t * hz - tick) > 1e-6:
            raise ValueError(
                f"the env's clock reads {t} s at control tick {tick}: it does not step at {hz} Hz"
            )
        self.history.observe(t, obs)
        if self.frames is not None and "images" in obs:
            self.frames.append(np.asarray(obs["images"][self.video_camera]).copy())
        return True

    def teacher_query(self) -> tuple | None:
        """policy.reference's arguments when a teacher query starts on this tick (serial queries on
        frame ticks; the chunk is computed now and usable `latency` later), else None."""
        teacher, policy = self.teacher, self.policy
        if not teacher.due(self.t, self.obs):
            return None
        eps = reference_noise(self.seed, teacher.count, (policy.horizon, policy.action_dim))
        self._reference_ready = teacher.start(self.t)
        return self.t, self.obs, self.env.task.instruction, self.history, eps

    def regeneration_query(self) -> tuple | None:
        """policy.regenerate's arguments when the chunk is re-generated on this tick (see the
        module doc), else None."""
        if not (
            self.teacher.regeneration_due(self.t, self.tick) and self.policy.regenerates_at(self.t)
        ):
            return None
        self._reference_ready = self.teacher.start(self.t, regeneration=True)
        return self.t, self.history

    def submit(self, reference) -> None:
        """The reference of this tick's teacher query (or re-generation: its chunk's t_k)."""
        reference_id = self.executor.submit_reference(reference, ready_time=self._reference_ready)
        self.teacher.start_times[reference_id] = reference.query_time

    def student_query(self) -> tuple | None:
        """policy.correct's arguments when a student query starts on this tick (on its tick grid,
        usable from t + student_latency on: the next tick at 2.4 ms), else None."""
        t = self.t
        if not (
            self.policy.uses_student
            and self.tick % self.config.student_every == 0
            and self.student_ready <= t + TIME_EPS
        ):
            return None
        self._query = self.executor.start_student_query(t)
        return None if self._query is None else (self._query, self.obs, self.history)

    def complete(self, result) -> None:
        """The result (dF_hat, dD_hat) of this tick's student query."""
        self.student_ready = self.t + self.config.student_latency_s
        self.executor.complete_student_query(self._query.id, result, ready_time=self.student_ready)
        self.n_student += 1

    def act(self, cmd) -> None:
        """The command of this tick (executor.command(t): an executor Command, or None while no
        reference is ready), its trace row, and the env step to the next tick."""
        t, env = self.t, self.env
        command = self.hold if cmd is None else sim_command(cmd)
        self.student_ticks += source_code(cmd) == 2
        if cmd is not None and cmd.source == "student":
            self.ages.append(cmd.cache_age_s)
            self.beyond_ticks += cmd.beyond_range
        self.stale_ticks += cmd is not None and cmd.beyond_range and cmd.source != "student"
        if self.recorder is not None:
            age = np.nan if cmd is None else t - self.teacher.start_times[cmd.reference_id]
            self.recorder.add(t, self.obs, self.true_wrench, command.pos, cmd, age, self.filtered)
        self.obs = env.step(command)
        self.tick += 1
        self.end.stepped(self.tick)

    def result(self) -> EpisodeResult:
        env, policy, hz, tick = self.env, self.policy, self.hz, self.tick
        success, failed, completion_s = self.end.outcome()
        return EpisodeResult(
            method=policy.name,
            seed=int(self.seed),
            success=success,
            failed=failed,
            completion_s=completion_s,
            peak_force_n=self.peaks.filtered,
            duration_s=tick / hz,
            safety_stop=bool(env.safety_stopped()),
            reference_queries=self.teacher.count,
            student_queries=self.n_student,
            student_fraction=self.student_ticks / max(tick, 1),
            wall_s=time.perf_counter() - self.wall_start,
            peak_true_force_n=self.peaks.true,
            student_wrench_input_max_n=policy.input_max["student"],
            teacher_wrench_input_max_n=policy.input_max["teacher"],
            corrections_beyond_range=int(self.beyond_ticks),
            stale_reference_ticks=int(self.stale_ticks),
            correction_cache_ages_s=np.asarray(self.ages, np.float64),
            trace=None if self.recorder is None else self.recorder.arrays(),
            frames=self.frames,
            regenerations=self.teacher.regenerations,
        )


def run_episode(
    env,
    policy: Policy,
    config: AgentConfig,
    seed: int,
    *,
    trace: bool = False,
    video_camera: str | None = None,
) -> EpisodeResult:
    """Run one episode of `policy` in `env` from `env.reset(seed)` (see the module
    doc for the timeline).

    env: a sim Env (or anything with reset(seed) -> obs, step(sim.Command) -> obs, success(),
    failed(), safety_stopped(), true_contact_wrench() (A, 6), n_arms and
    task.time_limit / task.instruction). With `trace`, result.trace holds the per-tick arrays of
    fdl.deploy.trace. With `video_camera`, result.frames holds that camera's frames (H, W, 3) uint8.
    """
    episode = _Episode(env, policy, config, seed, trace, video_camera)
    while episode.observe():
        query = episode.teacher_query()
        if query is not None:
            episode.submit(policy.reference(*query))
        query = episode.regeneration_query()
        if query is not None:
            episode.submit(policy.regenerate(*query))
        query = episode.student_query()
        if query is not None:
            episode.complete(policy.correct(*query))
        episode.act(episode.executor.command(episode.t))
    return episode.result()


@dataclass(frozen=True)
class EpisodeStart:
    """One episode of run_episodes: `make_env()` builds its env when a slot opens
    (run_episodes closes it)."""

    make_env: Callable[[], Any]
    config: AgentConfig
    seed: int
    trace: bool = False
    video_camera: str | None = None


def run_episodes(
    policy: Policy, episodes: Iterable[EpisodeStart], width: int, align_ticks: int = 1
) -> Iterator[tuple[int, EpisodeResult]]:
    """Episodes of one policy, `width` envs stepped in lockstep, the networks batched across them.

    Yields (index into `episodes`, result) as episodes end. Every tick, the teacher queries that
    start on it run as one call (Policy.reference_batch) and so do the student queries
    (Policy.correct_batch): each episode follows run_episode's to float rounding. Each env keeps its
    own executor (Policy.replica), renderer and clocks; a freed slot takes the next episode on a
    tick that is a multiple of `align_ticks` (teacher_period_ticks: the teacher queries of the
    episodes then fall on the same ticks). result.wall_s is the wall time the batch ran
    while the episode did.
    """
    if width < 1 or align_ticks < 1:
        raise ValueError(f"width and align_ticks must be >= 1, got {width} and {align_ticks}")
    replicas = [policy.replica() for _ in range(width)]
    pending = enumerate(episodes)
    slots: list[tuple[int, Any, _Episode] | None] = [None] * width
    tick, exhausted = 0, False
    try:
        while True:
            if not exhausted and tick % align_ticks == 0:
                for s in range(width):
                    if slots[s] is None:
                        nxt = next(pending, None)
                        if nxt is None:
                            exhausted = True
                            break
                        i, start = nxt
                        env = start.make_env()
                        slots[s] = (i, env, None)  # closed by the `finally` should the reset fail
                        slots[s] = (
                            i,
                            env,
                            _Episode(
                                env,
                                replicas[s],
                                start.config,
                                start.seed,
                                start.trace,
                                start.video_camera,
                            ),
                        )
            if all(slot is None for slot in slots):
                if exhausted:
                    return
                # nothing runs: straight to the next start tick
                tick = -(-tick // align_ticks) * align_ticks
                continue
            live = []
            for s, slot in enumerate(slots):
                if slot is None:
                    continue
                i, env, episode = slot
                if episode.observe():
                    live.append(episode)
                    continue
                result = episode.result()
                slots[s] = None
                env.close()
                yield i, result
            for query_of, network, deliver in (
                (_Episode.teacher_query, policy.reference_batch, _Episode.submit),
                (_Episode.regeneration_query, policy.regenerate_batch, _Episode.submit),
                (_Episode.student_query, policy.correct_batch, _Episode.complete),
            ):
                due = [(e, q) for e in live if (q := query_of(e)) is not None]
                if due:
                    for (episode, _), out in zip(
                        due, network([e.policy for e, _ in due], [q for _, q in due]), strict=True
                    ):
                        deliver(episode, out)
            for episode, cmd in zip(
                live, commands([e.executor for e in live], [e.t for e in live]), strict=True
            ):
                episode.act(cmd)
            tick += 1
    finally:
        for slot in slots:
            if slot is not None:
                slot[1].close()


def teacher_period_ticks(
    config: AgentConfig, direct: bool = False, sampler: ChunkSampler = PLAIN
) -> int:
    """Control ticks between teacher query starts when they repeat with a fixed period (no jitter;
    frames on the image-rate grid of sim.cameras; re-generations in between, as the episode clock
    runs them), else 1: run_episodes' align_ticks."""
    if config.latency_jitter_s > 0:
        return 1
    clock, hz = _TeacherClock(config, direct, 0, sampler), config.control_hz
    starts: list[int] = []
    frame = tick = 0
    while len(starts) < 5 and tick < 100000:
        t, frame_tick = tick / hz, math.ceil(frame * hz / config.image_hz - 1e-9)
        frame += tick == frame_tick
        if clock.due(t, {"images": None} if tick == frame_tick else {}):
            starts.append(tick)
            clock.start(t)
        elif clock.regeneration_due(t, tick):
            clock.start(t, regeneration=True)
        tick += 1
    gaps = set(np.diff(starts).tolist())
    return int(gaps.pop()) if len(gaps) == 1 else 1
