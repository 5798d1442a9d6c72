"""The control process of the wall-clock runtime: the executor and the student at the control rate
on the host clock, teacher queries in flight to their server, commands to the robot
(fdl.runtime.robot).

    settings = LoopSettings.from_run_config(cfg)
    loop = ControlLoop(robot, teacher, policy, settings, instruction, seed,
        ground_truth=robot.true_contact_wrench)
    loop.warm_up(timeout_s)         # one teacher and one student query on the robot's current state
    result = loop.run(seconds=30.0)        # or loop.run(until=robot.episode_ended)
    result.summary() -> {"ticks", "missed_ticks", "tick_period_ms_p50", ...};
    result.trace: per-tick arrays

More: docs/realtime.md, "The control loop's timeline".
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from omegaconf import DictConfig

from fdl.conventions.timing import TIME_EPS
from fdl.deploy.loop import AgentConfig, ContactPeaks, hold_command, sim_command
from fdl.deploy.trace import Trace
from fdl.runtime.clock import Tick, TickClock
from fdl.runtime.watchdog import Watchdog

# per-tick timing arrays (times in episode seconds): the tick's index, when it was due, started and
# sent its command, whether it missed its deadline, its student query's wall time (ms) and the time
# its result was ready (NaN: none)
TIMING = ("index", "due_s", "started_s", "sent_s", "missed", "student_ms", "student_ready_s")


@dataclass(frozen=True)
class LoopSettings:
    """The loop's rates (AgentConfig: the `data` and `deploy` keys) and its real-time
    keys (`realtime`)."""

    agent: AgentConfig
    tick_phase_s: float
    command_deadline_s: float
    watchdog_missed_ticks: int
    teacher_timeout_s: float
    # run() sets the epoch this far ahead: the children are told before the first tick
    start_lead_s: float = 0.5

    @property
    def period(self) -> float:
        return 1.0 / self.agent.control_hz

    @classmethod
    def from_run_config(cls, cfg: DictConfig) -> LoopSettings:
        r = cfg.realtime
        return cls(
            AgentConfig.from_run_config(cfg),
            float(r.tick_phase_ms) / 1000.0,
            float(r.command_deadline_ms) / 1000.0,
            int(r.watchdog_missed_ticks),
            float(r.teacher_timeout_s),
        )


def _quantile(values, q: float) -> float | None:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    return round(float(np.quantile(values, q)), 4) if values.size else None


@dataclass
class LoopResult:
    """One run of the loop: timing per tick (TIMING), the latencies, why it ended, the trace
    (fdl.deploy.trace)."""

    timing: dict[str, np.ndarray]
    period_s: float
    skipped_ticks: int
    references: list[
        tuple[float, float]
    ]  # (t_k, the episode time it was submitted ready at), by reference id
    reference_latency_ms: list[float]
    teacher_compute_ms: list[float]
    teacher_cpu_ms: list[float]
    cpu_s: float  # CPU time of the control process during the run (all its threads)
    # None: ran its time | "deadlines" | "teacher" (watchdog) | "robot" (fault) | "interrupt"
    stopped_by: str | None
    stop_reason: str | None
    trace: dict[str, np.ndarray] = field(repr=False)
    student_wrench_input_max_n: float | None = None

    def command_ms(self) -> np.ndarray:
        """(N,) when each tick's command was sent after its state tick (ms; NaN: none was),
        against the deadline."""
        return 1000.0 * (self.timing["sent_s"] - self.timing["index"] * self.period_s)

    def summary(self) -> dict:
        """The figures of the run (see fdl.runtime's module doc)."""
        timing = self.timing
        periods = np.diff(timing["started_s"]) * 1000.0
        ticks = int(timing["index"].size) + self.skipped_ticks
        missed = int(timing["missed"].sum()) + self.skipped_ticks
        return {
            "ticks": ticks,
            "missed_ticks": missed,
            "missed_fraction": round(missed / ticks, 5) if ticks else None,
            "skipped_ticks": self.skipped_ticks,
            "tick_period_ms_p50": _quantile(periods, 0.5),
            "tick_period_ms_p99": _quantile(periods, 0.99),
            "tick_period_ms_max": _quantile(periods, 1.0),
            "tick_start_late_ms_p99": _quantile(
                1000.0 * (timing["started_s"] - timing["due_s"]), 0.99
            ),
            "command_ms_p99": _quantile(self.command_ms(), 0.99),
            "reference_latency_ms_median": _quantile(self.reference_latency_ms, 0.5),
            "reference_latency_ms_p90": _quantile(self.reference_latency_ms, 0.9),
            "teacher_compute_ms_median": _quantile(self.teacher_compute_ms, 0.5),
            "teacher_cpu_ms_median": _quantile(self.teacher_cpu_ms, 0.5),
            "control_cpu_ms_per_tick": round(1000.0 * self.cpu_s / ticks, 4) if ticks else None,
            "reference_updates": len(self.reference_latency_ms),
            "student_latency_ms_median": _quantile(timing["student_ms"], 0.5),
            "student_latency_ms_p99": _quantile(timing["student_ms"], 0.99),
            "student_queries": int(np.isfinite(timing["student_ms"]).sum()),
            "student_wrench_input_max_n": self.student_wrench_input_max_n,
            "stopped_by": self.stopped_by,
            "stop_reason": self.stop_reason,
        }


class ControlLoop:
    """The control process's loop (see the module doc). `policy`: a fdl.deploy.policy.Policy (its
    executor and student run here; its teacher runs behind `teacher`, a
    fdl.runtime.teacher_server.TeacherClient)."""

    def __init__(
        self,
        robot,
        teacher,
        policy,
        settings: LoopSettings,
        instruction: str,
        seed: int,
        *,
        ground_truth: Callable[[], np.ndarray | None] | None = None,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if policy.sampler.not_in_realtime:
            raise ValueError(policy.sampler.not_in_realtime)
        self.robot, self.teacher, self.policy, self.settings = robot, teacher, policy, settings
        self.instruction, self.seed, self.ground_truth = instruction, int(seed), ground_truth
        self.clock, self.sleep = clock, sleep

    def _reset(self, epoch: float, watchdog: Watchdog) -> None:
        policy = self.policy
        policy.reset(self.seed)
        self.epoch, self.watchdog, self.executor, self.history = (
            epoch,
            watchdog,
            policy.executor,
            policy.history(),
        )
        self.hold = None  # the pose of the first state: commanded until a reference is ready
        self.traced: list[
            tuple
        ] = []  # per tick: Trace.add's arguments but the filtered force (after the run)
        self.rows: dict[str, list] = {k: [] for k in TIMING}
        self.latency_ms: list[float] = []
        self.compute_ms: list[float] = []
        self.cpu_ms: list[float] = []
        self.references: list[
            tuple[float, float]
        ] = []  # by reference id (submission order): (t_k, ready at)
        self.last_wrench = self.last_start = self.student_ready = -math.inf
        self.queries = 0

    def warm_up(self, timeout_s: float) -> None:
        """One teacher query (through its server) and one student query on the robot's current state
        before the run: a network's first calls are slower (allocation, lazy initialisation). The
        results are discarded (the policy is reset); a robot without a state yet is
        not warmed up with."""
        robot, policy, teacher = self.robot, self.policy, self.teacher
        proprio, wrench, frames = robot.proprio(), robot.wrench(), robot.frames()
        if proprio is None or wrench is None or frames is None:
            return
        obs = {
            "time": 0.0,
            "tcp_pos": proprio.tcp_pos,
            "tcp_rot": proprio.tcp_rot,
            "gripper": proprio.gripper,
            "wrench": wrench.wrench,
            "images": frames.images,
        }
        policy.reset(self.seed)
        history = policy.history()
        history.append(0.0, wrench.wrench)
        teacher.send(0, 0.0, obs, self.instruction, history, self.seed)
        deadline = self.clock() + timeout_s
        while (reply := teacher.poll()) is None:
            if self.clock() > deadline or teacher.exited():
                raise RuntimeError(
                    f"the teacher did not answer its warm-up query within {timeout_s:g} s"
                )
            self.sleep(0.001)
        if policy.uses_student:
            policy.executor.submit_reference(reply.reference, ready_time=0.0)
            policy.correct(policy.executor.start_student_query(0.0), obs, history)
        policy.reset(self.seed)

    def run(
        self, seconds: float | None = None, until: Callable[[], bool] | None = None
    ) -> LoopResult:
        """Run until `seconds` of episode time have passed or `until()` holds (checked every tick),
        a stop or Ctrl-C."""
        if seconds is None and until is None:
            raise ValueError("run the loop for some seconds or until a condition holds")
        s, robot = self.settings, self.robot
        gc.collect()
        gc.freeze()  # what exists now is never collected again: shorter collections during the run
        epoch = self.clock() + s.start_lead_s
        watchdog = Watchdog(
            robot,
            self.teacher,
            epoch + s.command_deadline_s,
            s.period,
            s.watchdog_missed_ticks,
            s.teacher_timeout_s,
            self.clock,
        )
        self._reset(epoch, watchdog)
        ticks = TickClock(epoch + s.tick_phase_s, s.period, self.clock, self.sleep)
        # ticks k < end: t = k P < seconds
        end = math.inf if seconds is None else math.ceil(seconds / s.period - 1e-6)
        stopped_by = reason = None
        skipped = 0
        robot.start(epoch)
        watchdog.start()
        cpu = time.process_time()
        try:
            while True:
                tick = ticks.next()
                skipped += max(0, min(tick.index, end) - (tick.index - tick.skipped))
                if tick.index >= end:
                    break
                t = tick.index * s.period
                if watchdog.tripped is not None:
                    stopped_by, reason = watchdog.tripped
                    break
                if (fault := robot.fault()) is not None:
                    stopped_by, reason = "robot", fault
                    break
                if until is not None and until():
                    break
                self._tick(tick, t)
        except KeyboardInterrupt:
            stopped_by, reason = "interrupt", "interrupted (Ctrl-C or SIGTERM)"
        finally:
            cpu = time.process_time() - cpu
            watchdog.close()
            robot.stop()
            gc.unfreeze()
        timing = {k: np.asarray(v, np.float64) for k, v in self.rows.items()}
        timing["index"], timing["missed"] = (
            timing["index"].astype(np.int64),
            timing["missed"].astype(bool),
        )
        return LoopResult(
            timing,
            s.period,
            skipped,
            self.references,
            self.latency_ms,
            self.compute_ms,
            self.cpu_ms,
            cpu,
            stopped_by,
            reason,
            self._trace(),
            self.policy.input_max["student"],
        )

    def _trace(self) -> dict[str, np.ndarray]:
        """The run's trace (fdl.deploy.trace), built once the run is over: its filtered forces and
        correction magnitudes cost the loop nothing."""
        recorder, peaks = (
            Trace(self.executor),
            ContactPeaks(self.policy.n_arms, self.settings.agent.control_hz),
        )
        for t, obs, truth, command_pos, cmd, age in self.traced:
            recorder.add(t, obs, truth, command_pos, cmd, age, peaks.update(obs["wrench"], truth))
        return recorder.arrays()

    def _observe(self, t: float) -> dict | None:
        """The observation of this tick from the robot's latest readings (None before
        its first state)."""
        robot, epoch = self.robot, self.epoch
        proprio, wrench, frames = robot.proprio(), robot.wrench(), robot.frames()
        if proprio is None or wrench is None or proprio.time < epoch - TIME_EPS:
            return None  # no state of this run yet
        sample_time = wrench.time - epoch
        if sample_time > self.last_wrench + TIME_EPS:
            self.history.append(sample_time, wrench.wrench)
            self.last_wrench = sample_time
        obs = {
            "time": t,
            "tcp_pos": proprio.tcp_pos,
            "tcp_rot": proprio.tcp_rot,
            "gripper": proprio.gripper,
            "wrench": wrench.wrench,
        }
        if frames is not None and frames.time - epoch > t - self.settings.period + TIME_EPS:
            obs["images"] = frames.images  # taken since the previous tick: a frame tick
        if self.hold is None:
            self.hold = hold_command(obs)
        return obs

    def _receive(self, t: float) -> None:
        """A teacher reply that has arrived: submitted to the executor, ready at t."""
        reply = self.teacher.poll()
        if reply is not None:
            self.executor.submit_reference(reply.reference, ready_time=t)
            self.references.append((reply.reference.query_time, t))
            self.latency_ms.append(1000.0 * reply.latency_s)
            self.compute_ms.append(reply.compute_ms)
            self.cpu_ms.append(reply.cpu_ms)

    def _query_teacher(self, t: float, obs: dict) -> None:
        """The next teacher query, when it is due (the rules of fdl.deploy.loop)."""
        if (
            not self.teacher.busy
            and "images" in obs
            and t - self.last_start >= self.settings.agent.reference_period_s - TIME_EPS
        ):
            self.teacher.send(self.queries, t, obs, self.instruction, self.history, self.seed)
            self.queries, self.last_start = self.queries + 1, t

    def _student(self, tick: Tick, t: float, obs: dict) -> tuple[float, float]:
        """Run the student query of this tick, if one is due: (its wall time in ms, its ready
        time), NaN for none."""
        policy, executor = self.policy, self.executor
        if not (
            policy.uses_student
            and tick.index % self.settings.agent.student_every == 0
            and self.student_ready <= t + TIME_EPS
        ):
            return math.nan, math.nan
        begun = self.clock()
        query = executor.start_student_query(t)
        if query is None:
            return math.nan, math.nan
        result = policy.correct(query, obs, self.history)
        self.student_ready = max(t, self.clock() - self.epoch)
        executor.complete_student_query(query.id, result, ready_time=self.student_ready)
        return 1000.0 * (self.clock() - begun), self.student_ready

    def _tick(self, tick: Tick, t: float) -> None:
        epoch, rows = self.epoch, self.rows
        deadline = epoch + t + self.settings.command_deadline_s
        obs = self._observe(t)
        student_ms = student_ready = sent = math.nan
        cmd = None
        if obs is not None:
            self._receive(t)
            cmd = self.executor.command(t)
            command = self.hold if cmd is None else sim_command(cmd)
            self.robot.send(command)
            sent = self.clock()
            if sent <= deadline:
                self.watchdog.beat(deadline)
            # queries started at t are ready after t, so command(t) could not have used them: they
            # run once the command is out, off its deadline
            self._query_teacher(t, obs)
            student_ms, student_ready = self._student(tick, t, obs)
            # composed ahead: the next tick finds it memoized
            self.executor.command(t + self.settings.period)
        for key, value in zip(
            TIMING,
            (
                tick.index,
                tick.due - epoch,
                tick.started - epoch,
                sent - epoch,
                not sent <= deadline,
                student_ms,
                student_ready,
            ),
            strict=True,
        ):
            rows[key].append(value)
        if obs is not None:  # the trace row, after the command is out
            truth = None if self.ground_truth is None else self.ground_truth()
            truth = (
                np.full((self.policy.n_arms, 6), np.nan)
                if truth is None
                else np.asarray(truth, np.float64)
            )
            age = math.nan if cmd is None else t - self.references[cmd.reference_id][0]
            self.traced.append((t, obs, truth, command.pos, cmd, age))
