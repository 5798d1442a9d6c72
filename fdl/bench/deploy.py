"""Deployment cost on this CPU (small profile, one thread, freshly initialised networks):

    executor_tick_ms      one Executor.command(t) with a reference and a fresh student result each tick
    student_query_ms      one student query as the agent loop runs it (inputs + both passes)
    reference_query_ms    one teacher reference query (prefix + 10 Euler steps, agnostic mode)
    rollout_sim_s_per_wall_s   simulated seconds per wall second of whole usb_insertion episodes
                          (cameras on, latencies simulated) for ForceDelta and the Temporal Teacher

Medians over repeated calls. The networks are untrained (timing does not depend on the weights),
so the rollouts mostly time out: throughput is over fixed-length episodes.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np
import torch

import sim
from fdl.config import compose
from fdl.deploy.executor import ExecutorConfig
from fdl.deploy.loop import AgentConfig, run_episode
from fdl.deploy.policy import Policy
from fdl.methods import METHODS
from fdl.models.language import InstructionTokenizer
from fdl.models.teacher import TemporalTeacher, random_batch
from fdl.stages.stage3 import StudentModule

TASK = "usb_insertion"


def _median_ms(fn, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def _policies(cfg):
    instruction = sim.make_env(TASK, cameras=False).task.instruction
    vocab = InstructionTokenizer.from_instructions([instruction]).vocab
    teacher = TemporalTeacher.from_config(cfg, vocab, n_arms=1, n_cameras=len(cfg.data.cameras)).eval()
    batch = random_batch(teacher, 64, image_size=cfg.data.image_size, generator=torch.Generator().manual_seed(0))
    teacher.normalizer.fit(batch["state"], batch["actions"].flatten(0, 1), batch["force"].flatten(0, 1))
    student = StudentModule(cfg, n_arms=1, d_prefix=cfg.model.d_model,
                            normalizer_state=teacher.normalizer.state_dict()).eval().requires_grad_(False)
    d = cfg.data
    common = dict(cameras=tuple(d.cameras), image_size=d.image_size, history_s=d.force_history_s, control_hz=d.control_hz)
    full, direct = METHODS["full"], METHODS["temporal_teacher"]
    full = Policy(full.name, teacher, ExecutorConfig.from_run_config(cfg, **full.executor), full.reference_mode,
                  student=student, **common)
    direct = Policy(direct.name, teacher, ExecutorConfig.from_run_config(cfg, **direct.executor),
                    direct.reference_mode, **common)
    return full, direct


def measure(repeats: int = 200, episodes: int = 2, **_) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = compose(["small", f"tasks/{TASK}"])
        full, direct = _policies(cfg)
        env = sim.make_env(TASK, cameras=True, config=sim.EnvConfig(
            cameras=sim.CameraConfig(height=cfg.data.image_size, width=cfg.data.image_size)))
        agent = AgentConfig.from_run_config(cfg)
        obs = env.reset(seed=0)
        history = full.history()
        for tick in range(12):
            history.append(tick / 100, obs["wrench"])
        eps = torch.randn(1, full.horizon, full.action_dim, generator=torch.Generator().manual_seed(0))
        instruction = env.task.instruction
        with torch.inference_mode():
            reference_ms = _median_ms(lambda: full.reference(0.11, obs, instruction, history, eps), max(20, repeats // 10))
            full.reset()
            full.executor.submit_reference(full.reference(0.11, obs, instruction, history, eps), ready_time=0.11)
            query = full.executor.start_student_query(0.11)
            student_ms = _median_ms(lambda: full.correct(query, obs, history), repeats)
            result = full.correct(query, obs, history)
            full.executor.complete_student_query(query.id, result, ready_time=0.11)
            ticks = iter(np.arange(0.11, 100.0, 1e-4))
            executor_ms = _median_ms(lambda: full.executor.command(float(next(ticks))), repeats)
            rollout = {}
            for policy in (full, direct):
                sim_s = wall_s = 0.0
                for seed in range(episodes):
                    res = run_episode(env, policy, agent, seed)
                    sim_s, wall_s = sim_s + res.duration_s, wall_s + res.wall_s
                rollout[policy.name] = sim_s / wall_s
    finally:
        torch.set_num_threads(threads)
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one used",
        "threads": 1, "load_average_1min": os.getloadavg()[0], "profile": "small",
        "executor_tick_ms": executor_ms, "student_query_ms": student_ms, "reference_query_ms": reference_ms,
        "rollout_sim_s_per_wall_s": rollout,
    }
