"""One run of the wall-clock runtime (`fdl deploy realtime`, docs/realtime.md).

    report = realtime(cfg, "full", seconds=30.0)
        # the run's figures (and the paths of what it wrote)
    deployed = run_realtime(build, robot, cfg.realtime, settings, seed, seconds)
        # the same with any policy / robot

Evaluation (fdl.evaluate) simulates the teacher's and the student's latencies in simulator time;
this runs the deployment itself: the simulated robot in real time in a process of its own
(fdl.runtime.simulated, behind the protocol of fdl.runtime.robot), the teacher as a policy server in
another (fdl.runtime.teacher_server, or a remote one at realtime.teacher_endpoint), and the control
loop in this one (fdl.runtime.control: the executor and the student at data.control_hz on absolute
deadlines, fdl.runtime.clock), guarded by a watchdog (fdl.runtime.watchdog). The policy is built as
evaluation builds it (fdl.evaluate.specs.policy_spec, fdl.deploy.policy.build_policy), in this
process for the student and in the server for the teacher. The robot's episode starts from the
evaluation seed (default: the first evaluation trial of the task), so a run can be set beside
`fdl eval ... --trials 1`. Every child process is ended on the way out, on an error, Ctrl-C and
SIGTERM included (fdl.runtime.processes).

Outputs in `out` (default <run.root>/realtime/<task>-<env
variant>-<profile><suffix>-<method>-seed<seed>):
    config.yaml      the resolved config
    report.json      the figures: ticks, missed_ticks, tick_period_ms_p50/p99,
                     reference_latency_ms_median, student_latency_ms_median, reference_updates,
                     success, peak forces, ... (`realtime`'s return)
    trace.npz        the per-tick trace (fdl.deploy.trace arrays, the simulator's true wrench
                     included) and the tick timing (fdl.runtime.control.TIMING, prefixed timing_)
    plots/trace.png  force and corrections over the run (fdl.evaluate.plots.plot_trace)
    plots/timing.png tick periods, command times and both latencies (fdl.evaluate.plots.plot_timing)
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from fdl import runs
from fdl.deploy.policy import build_policy, usable_device
from fdl.evaluate import plots
from fdl.evaluate.rollouts import check_disjoint, deployed_approach_guard, env_variant, eval_seeds
from fdl.evaluate.specs import chunk_sampler, policy_spec
from fdl.runtime.control import ControlLoop, LoopResult, LoopSettings
from fdl.runtime.processes import interrupt_on_sigterm, realtime_priority
from fdl.runtime.simulated import SimulatedCell, SimulatedRobot
from fdl.runtime.teacher_server import TeacherClient, fingerprint, start_local_server

__all__ = ["RealtimeRun", "realtime", "run_realtime"]


def _output_dir(cfg: DictConfig, method: str, seed: int, out) -> Path:
    if out is not None:
        return Path(out)
    name = (
        f"{cfg.task.name}-{env_variant(cfg)}-{cfg.run.profile}"
        f"{runs.model_suffix(cfg)}-{method}-seed{seed}"
    )
    return Path(cfg.run.root) / "realtime" / name


def _remote_teacher(realtime: DictConfig) -> TeacherClient | None:
    """A client of the remote server at realtime.teacher_endpoint once it answers (its key pinned),
    None for the run's own server: checked before the run builds its networks, so a missing
    server ends it at once."""
    if realtime.teacher_endpoint is None:
        return None
    client = TeacherClient(str(realtime.teacher_endpoint), server_key=realtime.teacher_server_key)
    try:
        client.wait_ready(float(realtime.startup_timeout_s))
    except BaseException:
        client.close()
        raise
    return client


def _teacher(
    realtime: DictConfig, remote: TeacherClient | None, build: Callable, policy
) -> TeacherClient:
    """The run's own teacher server process, or the remote one, ready and serving
    this policy's models."""
    expected, shape = fingerprint(policy), (int(policy.horizon), int(policy.action_dim))
    if remote is None:
        return start_local_server(
            build,
            1000.0 * float(realtime.reference_delay_s),
            int(realtime.teacher_threads),
            float(realtime.startup_timeout_s),
            expected,
            str(usable_device(realtime.teacher_device)),
            shape,
        )
    remote.wait_ready(float(realtime.startup_timeout_s), expected, shape)
    return remote


@dataclass
class RealtimeRun:
    """What one run of the control loop leaves: its result, the robot's episode
    outcome and counters."""

    result: LoopResult
    outcome: dict
    robot_status: dict
    wall_s: float


def run_realtime(
    build: Callable,
    robot,
    realtime: DictConfig,
    settings: LoopSettings,
    seed: int,
    seconds: float | None,
) -> RealtimeRun:
    """Run the control loop of build()'s policy on `robot` (SimulatedRobot or any robot with its
    wait_ready, instruction, outcome, status, episode_ended and true_contact_wrench; its process may
    still be starting) with the teacher of `realtime` (the `realtime` config section), for `seconds`
    (None: until the episode ends).

    Owns both children: the teacher and the robot are closed on the way out, whatever ends the run
    (the end of its time, a stop, Ctrl-C or SIGTERM, an error), and every process is ended
    (fdl.runtime.processes)."""
    threads = torch.get_num_threads()
    with contextlib.ExitStack() as children:
        children.callback(robot.close)
        children.callback(torch.set_num_threads, threads)
        # the control process: the student at batch 1 gains nothing from threads
        torch.set_num_threads(1)
        with interrupt_on_sigterm():
            remote = _remote_teacher(realtime)
            if remote is not None:
                children.callback(remote.close)
            policy = build()
            teacher = _teacher(realtime, remote, build, policy)
            if remote is None:
                children.callback(teacher.close)
            robot.wait_ready(float(realtime.startup_timeout_s))
            loop = ControlLoop(
                robot,
                teacher,
                policy,
                settings,
                robot.instruction,
                seed,
                ground_truth=robot.true_contact_wrench,
            )
            loop.warm_up(float(realtime.startup_timeout_s))
            begun = time.perf_counter()
            with realtime_priority(realtime.control_priority):
                result = loop.run(
                    seconds=seconds, until=robot.episode_ended if seconds is None else None
                )
            return RealtimeRun(
                result, robot.outcome() or {}, robot.status(), time.perf_counter() - begun
            )


def _write(out: Path, cfg: DictConfig, report: dict, result, settings: LoopSettings) -> dict:
    """config.yaml, report.json, trace.npz and the plots; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    trace = {**result.trace, **{f"timing_{k}": v for k, v in result.timing.items()}}
    np.savez_compressed(out / "trace.npz", **trace)
    files = {
        "config": str(out / "config.yaml"),
        "report": str(out / "report.json"),
        "trace": str(out / "trace.npz"),
    }
    title = (
        f"{report['method']} on {report['task']} in real time (seed {report['seed']}, "
        f"+{report['reference_delay_s']:g} s emulated reference delay)"
    )
    if result.trace["time"].size:
        plots.plot_trace(
            result.trace,
            out / "plots" / "trace.png",
            title=title,
            threshold_n=float(cfg.deploy.contact_threshold_n),
        )
        files["trace_plot"] = str(out / "plots" / "trace.png")
    timing = {
        "tick_period_ms": np.diff(result.timing["started_s"]) * 1000.0,
        "command_ms": result.command_ms(),
        "reference_latency_ms": result.reference_latency_ms,
        "student_latency_ms": result.timing["student_ms"],
        "period_ms": 1000.0 * settings.period,
        "deadline_ms": 1000.0 * settings.command_deadline_s,
    }
    files["timing_plot"] = str(plots.plot_timing(timing, out / "plots" / "timing.png", title=title))
    runs.write_json_atomic(out / "report.json", json.loads(json.dumps({**report, "files": files})))
    return files


def realtime(
    cfg: DictConfig,
    method: str = "full",
    *,
    seconds: float | None = None,
    seed: int | None = None,
    out: str | Path | None = None,
) -> dict:
    """Run `method` (its trained runs: fdl.evaluate.specs) in real time on the simulated robot of
    cfg's task for `seconds` (None: realtime.seconds; null there: until the episode ends); the
    report (see the module doc)."""
    refused = chunk_sampler(cfg, method).not_in_realtime  # before anything loads
    if refused:
        raise ValueError(refused)
    spec = policy_spec(cfg, method)
    seed = eval_seeds(cfg, trials=1)[0] if seed is None else int(seed)
    check_disjoint(cfg, [seed])
    seconds = cfg.realtime.seconds if seconds is None else seconds
    with realtime_priority(cfg.realtime.control_priority):
        # where this user may not schedule in real time, refused here, before any process starts
        pass
    settings = LoopSettings.from_run_config(cfg)
    cell = SimulatedCell(
        str(cfg.task.name),
        env_variant(cfg),
        seed,
        int(cfg.data.image_size),
        deployed_approach_guard(cfg),
        settings.agent,
        settings.tick_phase_s,
        settings.command_deadline_s,
        cfg.realtime.control_priority,
    )
    load = os.getloadavg()
    deployed = run_realtime(
        functools.partial(build_policy, spec),
        SimulatedRobot(cell),
        cfg.realtime,
        settings,
        seed,
        None if seconds is None else float(seconds),
    )
    outcome, status = deployed.outcome, deployed.robot_status
    out = _output_dir(cfg, method, seed, out)
    report = {
        "method": method,
        "task": str(cfg.task.name),
        "env_variant": env_variant(cfg),
        "seed": seed,
        "seconds": seconds,
        "wall_s": round(deployed.wall_s, 3),
        "reference_delay_s": float(cfg.realtime.reference_delay_s),
        "teacher_endpoint": cfg.realtime.teacher_endpoint,
        **deployed.result.summary(),
        "success": bool(outcome.get("success", False)),
        "episode": outcome,
        "peak_force_n": outcome.get("peak_force_n"),
        "peak_true_force_n": outcome.get("peak_true_force_n"),
        "robot_late_ticks": status["late_ticks"],
        "robot_held_ticks": status["held_ticks"],
        "robot_cpu_ms_per_tick": round(1000.0 * status["cpu_s"] / status["tick"], 4)
        if status["tick"]
        else None,
        "load_average_1min": [round(load[0], 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
        "out": str(out),
    }
    report["files"] = _write(out, cfg, report, deployed.result, settings)
    return json.loads(json.dumps(report))
