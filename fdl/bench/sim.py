"""Simulator speed: real-time factor of the 100 Hz control loop and of expert collection with cameras.

Both run the task's scripted expert (so contacts happen as in real episodes) on one core:
`control` without cameras and without recording, `collect` with the recorder writing an episode
with both cameras at 30 Hz. Real-time factor = simulated seconds / wall seconds.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time

import numpy as np

import sim
from sim.dataset import write_episode
from sim.recorder import record_episode


def _control_rtf(task: str, episodes: int) -> float:
    env = sim.make_env(task, cameras=False)
    sim_s = wall_s = 0.0
    for seed in range(episodes):
        obs = env.reset(seed=seed)
        expert = sim.make_expert(task, seed=seed)
        expert.reset(obs)
        start = time.perf_counter()
        while not (env.timed_out() or env.success() or env.failed()):
            obs = env.step(expert.act(obs))
        wall_s += time.perf_counter() - start
        sim_s += env.time
    return sim_s / wall_s


def _collect_rtf(task: str, episodes: int) -> float:
    sim_s = wall_s = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(episodes):
            start = time.perf_counter()
            record = record_episode(task, seed=seed, cameras=True)
            write_episode(tmp, record.episode)
            wall_s += time.perf_counter() - start
            sim_s += record.duration_s
    return sim_s / wall_s


def measure(episodes: int = 3, tasks: list[str] | None = None, **_) -> dict:
    tasks = tasks or list(sim.TASKS)
    per_task = {t: {"control": _control_rtf(t, episodes), "collect": _collect_rtf(t, episodes)} for t in tasks}
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one used",
        "episodes_per_task": episodes,
        "per_task": per_task,
        "realtime_factor_control": float(np.mean([v["control"] for v in per_task.values()])),
        "realtime_factor_collect": float(np.mean([v["collect"] for v in per_task.values()])),
    }
