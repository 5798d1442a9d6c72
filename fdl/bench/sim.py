"""Simulator speed: real-time factor of the 100 Hz control loop and of expert
collection with cameras.

Both run the task's scripted expert (so contacts happen as in real episodes) in this one process:
`control` without cameras and without recording, `collect` with the recorder writing an episode
with every camera at 30 Hz (two for a single-arm task, three for a bimanual one). Real-time
factor = simulated seconds / elapsed seconds, reported twice: over wall time, and over the process's
CPU time (all its threads). On a shared machine the wall figure drops with the load; the CPU figure
is what one dedicated core delivers. The headline keys are the CPU-time figures; the load average is
recorded beside them. `realtime_factor_control` and `realtime_factor_collect` are the means over the
single-arm tasks; the `_bimanual` keys the means over the two-arm tasks (each task's arm count is in
`per_task`). Both run the default controller, its approach guard on;
`realtime_factor_control_unguarded` (and `_bimanual_unguarded`) time the control loop with the guard
off, so the guard's cost is their ratio.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from contextlib import contextmanager

import numpy as np

import sim
from sim.controller import SafetyLimits
from sim.dataset import write_episode
from sim.env import EnvConfig
from sim.recorder import record_episode


@contextmanager
def _clock(totals: dict):
    wall, cpu = time.perf_counter(), time.process_time()
    yield
    totals["wall"] += time.perf_counter() - wall
    totals["cpu"] += time.process_time() - cpu


def _arms(task: str) -> int:
    env = sim.make_env(task, cameras=False)
    try:
        return env.n_arms
    finally:
        env.close()


def _control(task: str, episodes: int, approach_guard: bool = True) -> dict:
    env = sim.make_env(
        task, cameras=False, config=EnvConfig(limits=SafetyLimits(approach_guard=approach_guard))
    )
    totals = {"sim": 0.0, "wall": 0.0, "cpu": 0.0}
    for seed in range(episodes):
        obs = env.reset(seed=seed)
        expert = sim.make_expert(task, seed=seed)
        expert.reset(obs)
        with _clock(totals):
            while not (env.timed_out() or env.success() or env.failed()):
                obs = env.step(expert.act(obs))
        totals["sim"] += env.time
    return totals


def _collect(task: str, episodes: int) -> dict:
    totals = {"sim": 0.0, "wall": 0.0, "cpu": 0.0}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(episodes):
            with _clock(totals):
                record = record_episode(task, seed=seed, cameras=True)
                write_episode(tmp, record.episode)
            totals["sim"] += record.duration_s
    return totals


def _factors(totals: dict) -> dict:
    return {"wall": totals["sim"] / totals["wall"], "cpu": totals["sim"] / totals["cpu"]}


def measure(episodes: int = 3, tasks: list[str] | None = None, **_) -> dict:
    tasks = tasks or list(sim.TASKS)
    per_task = {
        t: {
            "arms": _arms(t),
            "control": _factors(_control(t, episodes)),
            "control_unguarded": _factors(_control(t, episodes, approach_guard=False)),
            "collect": _factors(_collect(t, episodes)),
        }
        for t in tasks
    }

    def mean(kind, clock, bimanual=False):
        values = [v[kind][clock] for v in per_task.values() if (v["arms"] > 1) == bimanual]
        return float(np.mean(values)) if values else None

    return {
        "machine": (
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one process"
        ),
        "load_average_1min": os.getloadavg()[0],
        "episodes_per_task": episodes,
        "per_task": per_task,
        "realtime_factor_control": mean("control", "cpu"),
        "realtime_factor_collect": mean("collect", "cpu"),
        "realtime_factor_control_wall": mean("control", "wall"),
        "realtime_factor_collect_wall": mean("collect", "wall"),
        "realtime_factor_control_bimanual": mean("control", "cpu", bimanual=True),
        "realtime_factor_collect_bimanual": mean("collect", "cpu", bimanual=True),
        "realtime_factor_control_bimanual_wall": mean("control", "wall", bimanual=True),
        "realtime_factor_collect_bimanual_wall": mean("collect", "wall", bimanual=True),
        "realtime_factor_control_unguarded": mean("control_unguarded", "cpu"),
        "realtime_factor_control_bimanual_unguarded": mean(
            "control_unguarded", "cpu", bimanual=True
        ),
    }
