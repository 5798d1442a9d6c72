"""Deployment cost on this CPU (small profile, one thread, freshly initialised networks).

    figures = measure(repeats=200, episodes=2, batch=None)
        # the JSON object `fdl bench deploy --json` prints

Every figure (query and tick costs per method, rollout throughput batched and not) is defined in
BENCHMARKS.md, "How `fdl bench deploy` measures".
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np
import torch

import sim
from fdl.config import compose
from fdl.data.windows import episode_windows
from fdl.deploy.executor import ExecutorConfig
from fdl.deploy.frames import on_demand_frames
from fdl.deploy.loop import (
    AgentConfig,
    EpisodeStart,
    run_episode,
    run_episodes,
    teacher_period_ticks,
)
from fdl.deploy.policy import Policy
from fdl.evaluate.specs import chunk_sampler, method_config
from fdl.methods import METHODS, package
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.stages.student import StudentModule
from sim.recorder import RecorderConfig, record_episode

TASK = "usb_insertion"
EPISODE_S = 6.0  # simulated seconds per rollout episode (untrained networks never succeed)


def _median_ms(fn, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def _teacher(cfg, vocab: list[str], demo) -> TemporalTeacher:
    """An untrained teacher of `cfg` with the statistics of one expert demonstration: corrections of
    an untrained student then have a demonstration's scale and the executor clips them as rarely as
    a trained student's (with statistics of random data every correction is metres and radians, and
    the clip's rotation path would run on every tick)."""
    teacher = TemporalTeacher.from_config(
        cfg, vocab, n_arms=1, n_cameras=len(cfg.data.cameras)
    ).eval()
    d = cfg.data
    w = episode_windows(
        demo,
        tuple(d.cameras),
        teacher.horizon,
        d.force_history_s,
        d.control_hz,
        d.image_hz,
        teacher.force_signal,
    )
    teacher.normalizer.fit(
        torch.from_numpy(w.state),
        torch.from_numpy(w.actions[w.action_mask]),
        torch.from_numpy(w.force[:, -1]),
    )
    return teacher


def _policies(cfg):
    instruction = sim.make_env(TASK, cameras=False).task.instruction
    vocab = InstructionTokenizer.from_instructions([instruction]).vocab
    d = cfg.data
    demo = record_episode(
        TASK, seed=0, cameras=True, config=RecorderConfig.with_image_size(d.image_size)
    ).episode
    teacher = _teacher(cfg, vocab, demo)
    student = (
        StudentModule(
            cfg,
            n_arms=1,
            d_prefix=cfg.model.d_model,
            normalizer_state=teacher.normalizer.state_dict(),
        )
        .eval()
        .requires_grad_(False)
    )
    common = dict(
        cameras=tuple(d.cameras),
        image_size=d.image_size,
        history_s=d.force_history_s,
        control_hz=d.control_hz,
    )
    full, direct = METHODS["full"], METHODS["temporal_teacher"]
    full = Policy(
        full.name,
        teacher,
        ExecutorConfig.from_run_config(cfg, **full.executor),
        full.reference_mode,
        student=student,
        **common,
    )
    direct = Policy(
        direct.name,
        teacher,
        ExecutorConfig.from_run_config(cfg, **direct.executor),
        direct.reference_mode,
        **common,
    )
    rtc = METHODS["rtc"]
    rtc = Policy(
        rtc.name,
        teacher,
        ExecutorConfig.from_run_config(cfg, **rtc.executor),
        rtc.reference_mode,
        sampler=chunk_sampler(cfg, rtc.name),
        **common,
    )
    ta_vla = METHODS["ta_vla"]
    ta_vla = Policy(
        ta_vla.name,
        _teacher(method_config(cfg, ta_vla.name), vocab, demo),
        ExecutorConfig.from_run_config(cfg, **ta_vla.executor),
        ta_vla.reference_mode,
        **common,
    )
    implicit_rdp, rtc_trained = (
        _package_policy(cfg, name, vocab, teacher, common)
        for name in ("implicit_rdp", "rtc_trained")
    )
    return full, direct, rtc, ta_vla, implicit_rdp, rtc_trained


def _package_policy(cfg, name: str, vocab, teacher, common: dict) -> Policy:
    """The policy of a method whose package owns its network (freshly initialised, the
    teacher's normalizer)."""
    row = METHODS[name]
    network = (
        package(row.package)
        .Network.from_config(
            compose(["small", f"tasks/{TASK}", row.overlay]),
            vocab,
            n_arms=1,
            n_cameras=len(common["cameras"]),
        )
        .eval()
    )
    network.normalizer.load_state_dict(teacher.normalizer.state_dict())
    return Policy(
        row.name,
        network,
        ExecutorConfig.from_run_config(cfg, **row.executor),
        row.reference_mode,
        sampler=chunk_sampler(cfg, row.name),
        **common,
    )


def _implicit_rdp_ms(policy: Policy, obs, instruction, repeats: int) -> tuple[float, float]:
    """Median ms of an ImplicitRDP chunk query at t = 0.1 s and of a re-generation
    of it 0.1 s later."""
    history = policy.history()
    for tick in range(21):
        history.append(tick / 100, obs["wrench"])
    eps = torch.randn(
        1, policy.horizon, policy.action_dim, generator=torch.Generator().manual_seed(0)
    )
    chunk_ms = _median_ms(lambda: policy.reference(0.1, obs, instruction, history, eps), repeats)
    return chunk_ms, _median_ms(lambda: policy.regenerate(0.2, history), repeats)


def _committed_query_ms(policy: Policy, obs, instruction, history, eps, repeats: int) -> float:
    """Median ms of a teacher query that follows a committed previous chunk (RTC's guidance needs
    autograd: call it outside inference mode)."""
    policy.reset()
    policy.executor.submit_reference(
        policy.reference(0.11, obs, instruction, history, eps), ready_time=0.3
    )
    return _median_ms(lambda: policy.reference(0.31, obs, instruction, history, eps), repeats)


def measure(repeats: int = 200, episodes: int = 2, batch: int | None = None, **_) -> dict:
    threads, env = torch.get_num_threads(), None
    torch.set_num_threads(1)
    try:
        cfg = compose(["small", f"tasks/{TASK}"])
        with (
            torch.random.fork_rng()
        ):  # the same untrained networks in every run: rollouts comparable across runs
            torch.manual_seed(0)
            full, direct, rtc, ta_vla, implicit_rdp, rtc_trained = _policies(cfg)
        env = sim.make_env(
            TASK,
            cameras=True,
            config=sim.EnvConfig(
                cameras=sim.CameraConfig(height=cfg.data.image_size, width=cfg.data.image_size)
            ),
        )
        agent = AgentConfig.from_run_config(cfg, time_limit_s=EPISODE_S)
        width = int(cfg.deploy.batch if batch is None else batch)
        obs = env.reset(seed=0)
        history, torques = full.history(), ta_vla.history()
        for tick in range(12):
            history.observe(tick / 100, obs)
            torques.observe(tick / 100, obs)
        eps = torch.randn(
            1, full.horizon, full.action_dim, generator=torch.Generator().manual_seed(0)
        )
        instruction = env.task.instruction
        few = max(20, repeats // 10)
        rtc_ms = _committed_query_ms(rtc, obs, instruction, history, eps, few)
        with torch.inference_mode():
            rtc_trained_ms = _committed_query_ms(rtc_trained, obs, instruction, history, eps, few)
            reference_ms = _median_ms(
                lambda: full.reference(0.11, obs, instruction, history, eps), few
            )
            direct_ms = _median_ms(
                lambda: direct.reference(0.11, obs, instruction, history, eps), few
            )
            ta_vla_ms = _median_ms(
                lambda: ta_vla.reference(0.11, obs, instruction, torques, eps), few
            )
            chunk_ms, regeneration_ms = _implicit_rdp_ms(implicit_rdp, obs, instruction, few)
            full.reset()
            full.executor.submit_reference(
                full.reference(0.11, obs, instruction, history, eps), ready_time=0.11
            )
            query = full.executor.start_student_query(0.11)
            student_ms = _median_ms(lambda: full.correct(query, obs, history), repeats)
            result = full.correct(query, obs, history)
            full.executor.complete_student_query(query.id, result, ready_time=0.11)
            ticks = iter(np.arange(0.11, 100.0, 1e-4))
            executor_ms = _median_ms(lambda: full.executor.command(float(next(ticks))), repeats)
            rollout = {
                policy.name: _rollouts(
                    env, policy, agent, episodes, width, on_demand=policy is full
                )
                for policy in (full, direct)
            }
    finally:
        torch.set_num_threads(threads)
        if env is not None:
            env.close()
    ours = rollout["full"]
    return {
        "machine": (
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one used"
        ),
        "threads": 1,
        "load_average_1min": os.getloadavg()[0],
        "profile": "small",
        "executor_tick_ms": executor_ms,
        "student_query_ms": student_ms,
        "reference_query_ms": reference_ms,
        "direct_query_ms": direct_ms,
        "rtc_query_ms": rtc_ms,
        "rtc_latency_factor": rtc_ms / direct_ms,
        "rtc_trained_query_ms": rtc_trained_ms,
        "ta_vla_query_ms": ta_vla_ms,
        "implicit_rdp_chunk_ms": chunk_ms,
        "implicit_rdp_regeneration_ms": regeneration_ms,
        "implicit_rdp_chunk_vs_reference": chunk_ms / reference_ms,
        "rollout_sim_s_per_wall_s": ours["batched"],
        "rollout_sim_s_per_wall_s_unbatched": ours["unbatched"],
        "rollout_speedup_batched": ours["batched"] / ours["unbatched"],
        "rollout_batch": width,
        "rollout_episode_s": EPISODE_S,
        "rollout_episodes": {"batched": max(width, episodes), "unbatched": episodes},
        "rollout_sim_s_per_wall_s_unbatched_on_demand_frames": ours["unbatched_on_demand_frames"],
        "rollout_by_method": {
            k: {"batched": v["batched"], "unbatched": v["unbatched"]} for k, v in rollout.items()
        },
        "rollout_unbatched_identical": all(v["unbatched_identical"] for v in rollout.values()),
        "rollout_batched_peak_force_max_diff_n": max(
            v["batched_peak_force_max_diff_n"] for v in rollout.values()
        ),
    }


def _rollouts(env, policy, agent, episodes: int, width: int, on_demand: bool = False) -> dict:
    """Throughput (sim s / wall s) of `episodes` episodes one at a time on `env` (every frame
    rendered: today's path), with `on_demand` also on an env drawing only the frames read
    (fdl.deploy.frames), and of max(width, episodes) episodes in lockstep batches of `width` on such
    envs (the same seeds first); whether the unbatched episodes came out the same both ways, and how
    far the batched ones are from them in peak force."""

    def one_at_a_time(env):
        results, start = [], time.perf_counter()
        for seed in range(episodes):
            results.append(run_episode(env, policy, agent, seed))
        return results, sum(r.duration_s for r in results) / (time.perf_counter() - start)

    unbatched, out = one_at_a_time(env)
    out = {"unbatched": out}
    make = lambda: on_demand_frames(sim.make_env(TASK, cameras=True, config=env.config))  # noqa: E731
    runs = [unbatched]
    if on_demand:
        lazy = make()
        try:
            results, out["unbatched_on_demand_frames"] = one_at_a_time(lazy)
        finally:
            lazy.close()
        runs.append(results)
    starts = [EpisodeStart(make, agent, seed) for seed in range(max(width, episodes))]
    start = time.perf_counter()
    batched = dict(run_episodes(policy, starts, width, teacher_period_ticks(agent, policy.direct)))
    out["batched"] = sum(r.duration_s for r in batched.values()) / (time.perf_counter() - start)
    out["unbatched_identical"] = (
        all(_same(a, b) for a, b in zip(*runs, strict=True)) if len(runs) > 1 else True
    )
    out["batched_peak_force_max_diff_n"] = max(
        abs(batched[i].peak_force_n - unbatched[i].peak_force_n) for i in range(episodes)
    )
    return out


def _same(a, b) -> bool:
    """Equal outcomes: every field but the wall time (success, peak forces, duration,
    query counts, ...)."""
    strip = lambda r: {k: v for k, v in r.row().items() if k != "wall_s"}  # noqa: E731
    return strip(a) == strip(b)
