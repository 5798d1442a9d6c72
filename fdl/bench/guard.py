"""The approach guard's trade-off (sim.controller.SafetyLimits.approach_guard): impacts bounded
against demonstrations changed, for the default guard and looser ones.

For every setting (approach_speed m/s, braking_distance m, approach_zone m;
"off": no guard) and task:
  plunge_peak_true_force_n   the largest true contact force (N) of a plunge: the TCP commanded 0.3 m
                             below the table from the initial state of seeds 0-2 for 2.5 s, the
                             contact reflex lifted (`plunge`), so the figure is what the guard alone
                             makes of a full-speed descent onto what lies below
  expert_guard_ticks         per expert episode (seeds 0 .. episodes-1, no cameras), the control
                             ticks in which the guard capped the expert's command: any tick means
                             other trajectories than the expert's without the guard
  expert_success             expert episodes that succeeded
Headline per setting: the worst plunge over the tasks and the number of tasks whose
experts the guard touched.
"""

from __future__ import annotations

import os
import platform

import numpy as np

import sim
from sim.controller import SafetyLimits
from sim.env import Command, EnvConfig
from sim.recorder import RecorderConfig, record_episode

# (approach_speed, braking_distance, approach_zone): the default first, then looser ones
SETTINGS = (
    (0.06, 0.03, 0.08),
    (0.08, 0.03, 0.12),
    (0.10, 0.03, 0.10),
    (0.12, 0.03, 0.08),
    (0.20, 0.03, 0.08),
)
PLUNGE_SEEDS = (0, 1, 2)


def plunge(env, seed: int = 0, seconds: float = 2.0) -> tuple[float, float]:
    """Command every arm's TCP 0.3 m below the table from the initial state of `seed` for `seconds`:
    the peak true contact force norm (N) and the lowest tracked (safety-limited)
    target height (m)."""
    obs = env.reset(seed=seed)
    pos, rot = obs["tcp_pos"].copy(), obs["tcp_rot"].copy()
    gripper = env.task.start_pose(env.params).gripper
    pos[:, 2] = -0.3
    peak, lowest = 0.0, np.inf
    for _ in range(int(seconds * sim.CONTROL_HZ)):
        env.step(Command(pos, rot, gripper))
        peak = max(peak, float(np.linalg.norm(env.true_contact_wrench()[:, :3], axis=1).max()))
        lowest = min(lowest, min(ctrl.target[0][2] for ctrl in env.controllers))
    return peak, lowest


def _limits(setting, **kwargs) -> SafetyLimits:
    if setting == "off":
        return SafetyLimits(approach_guard=False, **kwargs)
    speed, braking, zone = setting
    return SafetyLimits(
        approach_guard=True,
        approach_speed=speed,
        braking_distance=braking,
        approach_zone=zone,
        **kwargs,
    )


def _task(task: str, setting, episodes: int) -> dict:
    env = sim.make_env(
        task, cameras=False, config=EnvConfig(limits=_limits(setting, reflex_force=np.inf))
    )
    try:
        peak = max(plunge(env, seed, seconds=2.5)[0] for seed in PLUNGE_SEEDS)
    finally:
        env.close()
    config = RecorderConfig(env=EnvConfig(limits=_limits(setting)))
    records = [
        record_episode(task, seed=seed, cameras=False, config=config) for seed in range(episodes)
    ]
    return {
        "plunge_peak_true_force_n": peak,
        "expert_guard_ticks": [sum(arm["approach"] for arm in r.episode.safety) for r in records],
        "expert_success": sum(r.success for r in records),
    }


def measure(episodes: int = 3, tasks: list[str] | None = None, **_) -> dict:
    tasks = tasks or list(sim.TASKS)
    out = {}
    for setting in ("off", *SETTINGS):
        per_task = {task: _task(task, setting, episodes) for task in tasks}
        name = setting if setting == "off" else "speed {}, braking {}, zone {}".format(*setting)
        out[name] = {
            "worst_plunge_true_force_n": max(
                v["plunge_peak_true_force_n"] for v in per_task.values()
            ),
            "tasks_with_changed_demonstrations": sum(
                any(v["expert_guard_ticks"]) for v in per_task.values()
            ),
            "per_task": per_task,
        }
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "episodes": episodes,
        "tasks": tasks,
        "settings": out,
    }
