"""The deployment loop (fdl.deploy.loop, inputs, policy, trace): wrench histories as in training,
the simulated latency model, seeded noise, method -> checkpoint resolution, and one real (untrained)
rollout in the simulator."""

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from untrained import EYE6, rollout, untrained_policy

from fdl.config import ConfigError, compose
from fdl.conventions.layout import PER_ARM
from fdl.conventions.normalizer import Normalizer
from fdl.data.windows import wrench_histories
from fdl.deploy import Executor, ExecutorConfig, Reference
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.inputs import WrenchHistory, reference_noise
from fdl.deploy.loop import AgentConfig, run_episode
from fdl.deploy.policy import Policy
from fdl.deploy.trace import SOURCES
from fdl.evaluate.specs import method_config, policy_spec
from fdl.methods import METHODS
from fdl.models.prefix import Prefix

# --- wrench history -------------------------------------------------------------------------------


@pytest.mark.parametrize("n_arms", [1, 2])
def test_wrench_history_matches_the_training_windows(n_arms):
    rng = np.random.default_rng(0)
    times = np.arange(60) / 100.0
    wrench = rng.normal(size=(60, n_arms, 6)) * 5.0
    episode = {"wrench/time": times, "wrench/estimated": wrench}
    norm = Normalizer(PER_ARM * n_arms, PER_ARM * n_arms, 6 * n_arms)
    norm.wrench_mean.copy_(torch.randn(6 * n_arms))
    norm.wrench_std.copy_(torch.rand(6 * n_arms) + 0.5)
    norm.fitted.fill_(True)
    history = WrenchHistory(0.1, 100.0, n_arms)
    assert history.length == 11
    for i, t in enumerate(times):
        history.append(t, wrench[i])
        raw, mask = history.raw(t)
        ref_raw, ref_mask = wrench_histories(episode, np.array([t]), 0.1, 100.0)
        np.testing.assert_array_equal(raw, ref_raw[0])
        np.testing.assert_array_equal(mask, ref_mask[0])
        assert mask.sum() == min(i + 1, 11)  # left padding at the episode start, oldest first
        force, fmask = history.normalized(t, norm)
        expected = (
            norm.normalize_wrenches(torch.from_numpy(ref_raw))
            * torch.from_numpy(ref_mask)[..., None]
        )
        torch.testing.assert_close(force, expected, rtol=0, atol=0)
        assert fmask.dtype == torch.bool and fmask.shape == (1, 11)
    # the newest sample is the last grid point
    np.testing.assert_array_equal(
        history.raw(times[-1])[0][-1], wrench[-1].reshape(-1).astype(np.float32)
    )
    with pytest.raises(
        ValueError, match="reaches past the samples"
    ):  # older samples were dropped: never padding
        history.raw(times[20])


def test_wrench_history_rejects_bad_samples():
    history = WrenchHistory(0.1, 100.0, 1)
    with pytest.raises(ValueError, match="NaN or inf"):
        history.append(0.0, np.full((1, 6), np.nan))
    with pytest.raises(ValueError, match=r"\(1, 6\)"):
        history.append(0.0, np.zeros(6))
    history.append(0.0, np.zeros((1, 6)))
    with pytest.raises(ValueError, match="increasing time"):
        history.append(0.0, np.zeros((1, 6)))


def test_reference_noise_is_seeded_per_trial_and_query():
    a = reference_noise(100000, 3, (5, 10))
    assert a.shape == (1, 5, 10)
    torch.testing.assert_close(a, reference_noise(100000, 3, (5, 10)))
    assert not torch.allclose(a, reference_noise(100000, 4, (5, 10)))
    assert not torch.allclose(a, reference_noise(100001, 3, (5, 10)))


# --- the latency model on a fake env --------------------------------------------------------------


def identity_normalizer() -> Normalizer:
    norm = Normalizer(PER_ARM, PER_ARM, 6)
    norm.fitted.fill_(True)
    return norm


class FakeEnv:
    """A 100 Hz env with frames on the 30 Hz camera ticks (sim.cameras rule) and a
    recorded command stream."""

    n_arms = 1

    def __init__(self, time_limit=0.8):
        self.task = SimpleNamespace(time_limit=time_limit, instruction="press the button")
        self.frame_ticks = {math.ceil(k * 100 / 30 - 1e-9) for k in range(200)}

    def reset(self, seed=None):
        self.tick, self.commands = 0, []
        self.rng = np.random.default_rng(seed)
        return self._obs()

    def _obs(self):
        obs = {
            "time": self.tick / 100,
            "tcp_pos": np.array([[0.4, 0.0, 0.3]]),
            "tcp_rot": np.eye(3)[None],
            "gripper": np.array([0.5]),
            "wrench": self.rng.normal(size=(1, 6)),
        }
        if self.tick in self.frame_ticks:
            obs["images"] = {"external": np.zeros((8, 8, 3), np.uint8)}
        return obs

    def step(self, command):
        command.validate(1)
        self.commands.append(command)
        self.tick += 1
        return self._obs()

    def success(self):
        return False

    def failed(self):
        return False

    def safety_stopped(self):
        return False

    def true_contact_wrench(self):
        return np.zeros((1, 6))


class FakePolicy:
    """The Policy interface with analytic references (x = 1 cm * query index) and zero
    student corrections."""

    def __init__(self, variant="temporal_teacher", sleep_s=0.0, k_steps=5):
        self.name, self.n_arms, self.horizon, self.action_dim = variant, 1, 20, PER_ARM
        self.normalizer = identity_normalizer()
        self.executor = Executor(
            ExecutorConfig(**METHODS[variant].executor, k_steps=k_steps), self.normalizer, 1
        )
        self.direct = self.executor.config.direct_chunks
        self.sampler = ChunkSampler()  # plain teacher queries (Policy.sampler)
        self.latency_factor = 1.0
        self.sleep_s, self.k_steps = sleep_s, k_steps
        self.starts: list[float] = []

    @property
    def uses_student(self):
        return self.executor.uses_student

    def reset(self, seed=None):
        self.executor.reset()
        self.starts = []
        self.input_max = {"student": None, "teacher": None}

    def history(self):
        return WrenchHistory(0.1, 100.0, 1)

    def reference(self, t, obs, instruction, history, eps):
        assert "images" in obs and eps.shape == (1, self.horizon, self.action_dim)
        time.sleep(self.sleep_s)  # wall time spent "computing": must change nothing
        chunk = torch.zeros(self.horizon, PER_ARM, dtype=torch.float64)
        chunk[:, 0] = 0.01 * len(self.starts)
        chunk[:, 3:9] = torch.tensor(EYE6, dtype=torch.float64)
        chunk[:, 9] = 0.5
        self.starts.append(t)
        context = (
            None
            if self.direct
            else Prefix(torch.zeros(1, 2, 4), torch.ones(1, 2, dtype=torch.bool))
        )
        return Reference(
            chunk, torch.from_numpy(obs["tcp_pos"]), torch.from_numpy(obs["tcp_rot"]), t, context
        )

    def correct(self, query, obs, history):
        return torch.zeros(1, self.k_steps, 9), torch.zeros(1, self.k_steps, 9)


def first_tick_of(trace, ref_id):
    hits = np.flatnonzero(trace["reference_id"] == ref_id)
    return int(round(trace["time"][hits[0]] * 100)) if hits.size else None


@pytest.mark.parametrize("additional", [0.0, 0.1])
def test_a_reference_is_used_exactly_its_latency_after_its_frame_tick(additional):
    env, policy = FakeEnv(), FakePolicy()
    config = AgentConfig(reference_latency_s=0.19, additional_latency_s=additional)
    result = run_episode(env, policy, config, seed=5, trace=True)
    trace, latency = result.trace, 0.19 + additional
    assert result.reference_queries == len(policy.starts) >= 3
    for k, t_k in enumerate(policy.starts):
        tick_k = int(round(t_k * 100))
        assert tick_k in env.frame_ticks  # queries start on image frames
        if (
            k
        ):  # serial: the next query starts on the first frame at or after the previous one is ready
            ready_prev = policy.starts[k - 1] + latency
            assert t_k >= ready_prev - 1e-9
            assert not [f for f in env.frame_ticks if ready_prev - 1e-9 <= f / 100 < t_k - 1e-9]
        first = first_tick_of(trace, k)
        if first is not None:
            # usable exactly `latency` later, not before
            assert first == math.ceil((t_k + latency) * 100 - 1e-6)
    # nothing but holding before the first reference is ready
    ready0 = math.ceil(latency * 100 - 1e-6)
    assert (trace["source"][:ready0] == SOURCES.index("hold")).all()
    assert (trace["source"][ready0:] == SOURCES.index("reference")).all()


def test_the_timeline_does_not_depend_on_wall_time():
    fast = run_episode(FakeEnv(), FakePolicy(sleep_s=0.0), AgentConfig(), seed=1, trace=True)
    slow = run_episode(FakeEnv(), FakePolicy(sleep_s=0.03), AgentConfig(), seed=1, trace=True)
    assert slow.wall_s > fast.wall_s + 0.05
    for key in ("time", "source", "reference_id", "query_id", "step", "command_pos", "cache_age_s"):
        np.testing.assert_array_equal(fast.trace[key], slow.trace[key])


def test_student_results_are_used_from_the_tick_after_their_query():
    env, policy = FakeEnv(time_limit=0.5), FakePolicy("full")
    result = run_episode(env, policy, AgentConfig(student_latency_s=0.0024), seed=0, trace=True)
    trace = result.trace
    src = trace["source"]
    # t = 0.19: the reference is ready, no student result yet
    assert src[19] == SOURCES.index("reference")
    assert (src[20:] == SOURCES.index("student")).all()
    assert (
        trace["query_id"][20:] == np.arange(len(src) - 20)
    ).all()  # the query started on the previous tick
    assert result.student_queries == len(src) - 19
    # a 50 Hz student: every other tick starts a query; its result is held for the tick in between
    result = run_episode(
        FakeEnv(time_limit=0.5),
        FakePolicy("full"),
        AgentConfig(student_hz=50.0),
        seed=0,
        trace=True,
    )
    # even ticks once a reference is ready (t >= 0.19)
    assert result.student_queries == len(range(20, 50, 2))
    # a student slower than a tick: its result arrives later
    slow = run_episode(
        FakeEnv(time_limit=0.5),
        FakePolicy("full"),
        AgentConfig(student_latency_s=0.025),
        seed=0,
        trace=True,
    )
    assert slow.trace["source"][21] == SOURCES.index("reference")
    assert slow.trace["source"][22] == SOURCES.index("student")


def test_agent_config_validates():
    with pytest.raises(ValueError, match="must divide"):
        AgentConfig(student_hz=30.0)
    with pytest.raises(ValueError, match="reference_latency_s"):
        AgentConfig(reference_latency_s=-0.1)
    cfg = compose(["smoke"], ["deploy.additional_latency_s=0.05", "deploy.direct_latency_s=0.176"])
    agent = AgentConfig.from_run_config(cfg)
    assert agent.teacher_latency_s(direct=False) == pytest.approx(0.24)
    assert agent.teacher_latency_s(direct=True) == pytest.approx(0.226)


# --- methods -> runs ------------------------------------------------------------------------------


def test_every_method_has_a_config_and_a_stage(tmp_path):
    from fdl import runs

    cfg = compose(["smoke"], [f"run.root={tmp_path}"])
    for method in METHODS:
        mcfg = method_config(cfg, method)
        stage = METHODS[method].deploys
        if method in ("forcevla", "no_force_vla", "ta_vla", "implicit_rdp", "rtc_trained"):
            assert mcfg.run.teacher == method and stage == "stage1"
        elif method in (
            "demo_target",
            "zero_wrench_query",
            "no_schedule_replay",
            "single_head",
            "full_action",
            "a2c2",
        ):
            assert mcfg.run.variant == method and mcfg.run.teacher == "full" and stage == "stage3"
        else:
            assert mcfg is cfg
        with pytest.raises(FileNotFoundError, match="fdl train"):
            policy_spec(cfg, method)
    assert (
        METHODS["reference_only"].deploys == "stage2"
        and METHODS["temporal_teacher"].deploys == "stage1"
    )
    zero = method_config(cfg, "zero_wrench_query")
    # the full family's stage-1 teacher
    assert runs.run_dir(zero, "stage1") == runs.run_dir(cfg, "stage1")
    with pytest.raises(ConfigError, match="base config"):
        method_config(compose(["smoke", "ablations/single_head"]), "full")


# --- a real rollout -------------------------------------------------------------------------------


def test_a_real_rollout_on_the_smoke_profile():
    from sim import make_env
    from sim.recorder import RecorderConfig

    cfg = compose(["smoke"])
    policy = untrained_policy(cfg)
    env = make_env(
        cfg.task.name, cameras=True, config=RecorderConfig.with_image_size(cfg.data.image_size).env
    )
    try:
        result = run_episode(
            env, policy, AgentConfig.from_run_config(cfg, time_limit_s=0.5), seed=100000, trace=True
        )
    finally:
        env.close()
    trace = result.trace
    assert (
        result.duration_s == pytest.approx(0.5)
        and not result.success
        and result.completion_s is None
    )
    assert trace["time"].shape == (50,) and trace["wrench"].shape == (50, 1, 6)
    assert result.reference_queries == 3  # frames at 0, 0.2, 0.4 s (serial, 0.19 s latency)
    assert (
        (trace["source"][:19] == 0).all()
        and trace["source"][19] == 1
        and (trace["source"][20:] == 2).all()
    )
    assert (
        np.isfinite(trace["correction_m"][20:]).all() and np.isnan(trace["correction_m"][:20]).all()
    )
    assert result.peak_force_n >= 0.0 and 0.0 < result.student_fraction < 1.0
    # both peak figures: the filtered estimate (the trace's filtered_force_n) and
    # the true contact force
    assert result.peak_force_n == pytest.approx(trace["filtered_force_n"].max())
    assert result.peak_true_force_n == pytest.approx(
        np.linalg.norm(trace["true_wrench"][..., :3], axis=-1).max()
    )
    # agnostic teacher
    assert result.student_wrench_input_max_n > 0.0 and result.teacher_wrench_input_max_n is None
    # the same seed replays the same episode
    env = make_env(
        cfg.task.name, cameras=True, config=RecorderConfig.with_image_size(cfg.data.image_size).env
    )
    try:
        again = run_episode(
            env, policy, AgentConfig.from_run_config(cfg, time_limit_s=0.5), seed=100000, trace=True
        )
    finally:
        env.close()
    np.testing.assert_array_equal(again.trace["command_pos"], trace["command_pos"])


def _spy(policy) -> dict[str, list]:
    """Record the (force, mask) every wrench input of the teacher and the student receives."""
    seen: dict[str, list] = {"teacher": [], "student": []}
    force_token = policy.teacher.force_token

    def teacher_spy(force, mask, mode, batch_size, **kwargs):
        if force is not None:
            seen["teacher"].append((force.clone(), mask.clone()))
        return force_token(force, mask, mode, batch_size, **kwargs)

    fused_student = policy.student_inference

    def student_spy(context, force, mask, *args, **kwargs):
        seen["student"].append((force.clone(), mask.clone()))
        return fused_student(context, force, mask, *args, **kwargs)

    policy.teacher.force_token = teacher_spy
    policy.student_inference = student_spy
    return seen


def test_measured_zero_inputs_at_deployment_are_the_normalized_physical_zero():
    cfg = compose(["smoke"])
    policy = untrained_policy(
        cfg, "zeroed_correction_input", mode="zero_wrench", student_input="zeroed"
    )
    norm = policy.normalizer
    # the normalized 0 would read this
    norm.wrench_mean.copy_(torch.tensor([1.5, -2.0, 3.0, 0.1, -0.2, 0.05]))
    seen = _spy(policy)
    result = rollout(policy)
    zero = norm.normalize_wrenches(torch.zeros(6))
    for network in ("teacher", "student"):
        assert seen[network], network
        for force, mask in seen[network]:
            assert mask.all()
            torch.testing.assert_close(force, zero.expand_as(force), rtol=0, atol=1e-6)
    assert result.student_wrench_input_max_n == 0.0 and result.teacher_wrench_input_max_n == 0.0


def test_the_shuffled_input_is_another_episodes_real_wrench_deterministic_per_seed():
    from fdl.deploy.wrench_bank import WrenchBank
    from sim.recorder import record_episode

    cfg = compose(["smoke"])
    donor = record_episode(
        "usb_insertion", seed=1, cameras=False
    ).episode  # another episode (seed 1)
    bank = WrenchBank(
        {1: {k: donor[k] for k in ("wrench/time", "wrench/estimated")}},
        cfg.data.force_history_s,
        cfg.data.control_hz,
    )
    policy = untrained_policy(
        cfg, "shuffled_correction_input", student_input="shuffled", wrench_bank=bank
    )
    norm = policy.normalizer
    seen = _spy(policy)
    result = rollout(policy)
    replay = bank.replay(100000)
    assert replay == bank.replay(100000) and replay.offset_s != bank.replay(100001).offset_s
    assert len(seen["student"]) == result.student_queries > 10
    own = WrenchHistory(cfg.data.force_history_s, cfg.data.control_hz, 1)
    for tick, (time_s, wrench) in enumerate(
        zip(result.trace["time"], result.trace["wrench"], strict=True)
    ):
        own.append(time_s, wrench)
        if (
            tick < 19
        ):  # the first student query starts once the first reference is ready (t = 0.19 s)
            continue
        force, mask = seen["student"][tick - 19]
        received = norm.unnormalize_wrenches(force[0]).numpy()
        values, valid = replay.history(time_s)
        assert mask.all() and valid.all()
        # the donor's real history at s(t)
        np.testing.assert_allclose(received, values, rtol=1e-5, atol=1e-4)
        assert np.abs(received - own.raw(time_s)[0]).max() > 0.05  # not the trial's own history
    assert result.student_wrench_input_max_n > 0.1 and result.teacher_wrench_input_max_n is None


@pytest.mark.parametrize("rule", ["extrapolate", "reference_alone"])
def test_a_rollout_records_the_cache_ages_and_counts_the_corrections_beyond_the_trained_ones(rule):
    from dataclasses import replace

    from fdl.conventions.cache_age import age_summary

    cfg = compose(["smoke"])
    base = untrained_policy(cfg)
    base.student.cache_age = age_summary([0.15, 0.25])  # as recorded by a stage-3 checkpoint
    policy = Policy(
        "full",
        base.teacher,
        replace(base.executor.config, stale_reference=rule),
        "agnostic",
        cfg.data.cameras,
        cfg.data.image_size,
        cfg.data.force_history_s,
        cfg.data.control_hz,
        student=base.student,
    )
    # the student's record bounds the executor
    assert policy.executor.config.trained_max_age_s == 0.25
    # no_schedule_replay: trained on fresh references only
    base.student.cache_age = age_summary([0.0, 0.0])
    fresh = Policy(
        "no_schedule_replay",
        base.teacher,
        base.executor.config,
        "agnostic",
        cfg.data.cameras,
        cfg.data.image_size,
        cfg.data.force_history_s,
        cfg.data.control_hz,
        student=base.student,
    )
    assert math.isinf(fresh.executor.config.trained_max_age_s)  # no range to bound it
    result = rollout(policy, time_limit_s=0.8)
    source, ages = result.trace["source"], result.correction_cache_ages_s
    assert len(ages) == int((source == SOURCES.index("student")).sum()) > 0
    # a reference is used from its ready time, 0.19 s after its frame
    assert ages.min() >= 0.19 - 1e-9
    beyond = int((ages > 0.25 + 1e-6).sum())
    assert result.corrections_beyond_range == beyond
    if rule == "extrapolate":
        assert beyond > 0 and ages.max() > 0.3 and result.stale_reference_ticks == 0
    else:  # beyond-range corrections are replaced by the reference alone, never executed
        assert beyond == 0 and result.stale_reference_ticks > 0
        assert result.row()["stale_reference_ticks"] == result.stale_reference_ticks


# --- lockstep batches -----------------------------------------------------------------------------


def test_teacher_period_ticks():
    from fdl.deploy.loop import teacher_period_ticks

    # 0.19 s latency, 30 Hz frames: a query every 0.2 s
    assert teacher_period_ticks(AgentConfig()) == 20
    assert teacher_period_ticks(AgentConfig(latency_jitter_s=0.01)) == 1
    assert teacher_period_ticks(AgentConfig(additional_latency_s=0.01)) == 20
    # 0.24 s: the gaps alternate
    assert teacher_period_ticks(AgentConfig(additional_latency_s=0.05)) == 1


def _lockstep_setup(method, mode, kwargs):
    """A smoke policy, the envs of its episodes and five episodes of different
    lengths and latencies."""
    from fdl.deploy.frames import on_demand_frames
    from sim import make_env
    from sim.recorder import RecorderConfig

    cfg = compose(["smoke"])
    policy = untrained_policy(cfg, method, mode=mode, **kwargs)
    env_config = RecorderConfig.with_image_size(cfg.data.image_size).env
    eager_env = lambda: make_env(cfg.task.name, cameras=True, config=env_config)  # noqa: E731
    new_env = lambda: on_demand_frames(eager_env())  # noqa: E731
    # different lengths (slots are refilled), another latency in the middle (its teacher
    # queries fall elsewhere)
    agents = [
        AgentConfig.from_run_config(cfg, time_limit_s=limit, additional_latency_s=extra)
        for limit, extra in ((0.6, 0.0), (0.9, 0.0), (0.45, 0.05), (0.8, 0.0), (0.7, 0.0))
    ]
    seeds = [100000 + i for i in range(len(agents))]
    return policy, eager_env, new_env, agents, seeds


def _lockstep(policy, new_env, agents, seeds):
    from fdl.deploy.loop import EpisodeStart, run_episodes

    starts = [
        EpisodeStart(new_env, agent, seed, trace=True)
        for agent, seed in zip(agents, seeds, strict=True)
    ]
    return dict(run_episodes(policy, starts, width=3, align_ticks=20))


LOCKSTEP_CASES = [
    ("full", "agnostic", {}),
    ("zeroed_correction_input", "zero_wrench", {"student_input": "zeroed"}),
    ("temporal_teacher", "conditioned", {}),
]


@pytest.mark.parametrize(("method", "mode", "kwargs"), LOCKSTEP_CASES)
def test_an_episode_inside_a_lockstep_batch_follows_the_episode_alone(
    one_torch_thread, method, mode, kwargs
):
    """A batched network call rounds differently from a batch-1 call: over these short episodes the
    two paths agree to a tolerance far below any physical effect (micrometre commands), with
    the same queries."""
    policy, eager_env, new_env, agents, seeds = _lockstep_setup(method, mode, kwargs)
    calls = {"reference": [], "correct": []}
    reference_batch, correct_batch = policy.reference_batch, policy.correct_batch
    policy.reference_batch = lambda ps, qs: (
        calls["reference"].append(len(qs)) or reference_batch(ps, qs)
    )
    policy.correct_batch = lambda ps, qs: calls["correct"].append(len(qs)) or correct_batch(ps, qs)
    batched = _lockstep(policy, new_env, agents, seeds)
    assert sorted(batched) == list(range(len(agents)))
    assert max(calls["reference"]) == 3  # the teacher queries of a tick ran as one call
    if policy.uses_student:
        assert max(calls["correct"]) == 3
    for i, (agent, seed) in enumerate(zip(agents, seeds, strict=True)):
        env = eager_env()  # every frame rendered, one episode at a time: the unbatched path
        try:
            alone = run_episode(env, policy, agent, seed, trace=True)
        finally:
            env.close()
        together = batched[i]
        assert together.duration_s == pytest.approx(agent.time_limit_s)
        for key in ("duration_s", "reference_queries", "student_queries"):
            assert getattr(together, key) == getattr(alone, key), (i, key)
        assert together.peak_force_n == pytest.approx(alone.peak_force_n, rel=1e-3, abs=1e-3)
        assert together.trace.keys() == alone.trace.keys()
        for key in ("source", "step", "query_id", "reference_id"):
            np.testing.assert_array_equal(
                together.trace[key], alone.trace[key], err_msg=f"trial {i}: {key}"
            )
        for key in ("command_pos", "tcp_pos"):
            np.testing.assert_allclose(
                together.trace[key],
                alone.trace[key],
                rtol=0,
                atol=1e-6,
                err_msg=f"trial {i}: {key}",
            )


def test_the_same_lockstep_batches_give_the_same_episodes(one_torch_thread):
    """Determinism on one machine: the same episodes in the same batches twice give the same
    results, field for field and trace for trace (what `fdl eval` promises for the same command,
    lock and machine)."""
    policy, _, new_env, agents, seeds = _lockstep_setup(*LOCKSTEP_CASES[0])
    first, second = (
        _lockstep(policy, new_env, agents, seeds),
        _lockstep(policy, new_env, agents, seeds),
    )
    for i in first:
        rows = [{k: v for k, v in r.row().items() if k != "wall_s"} for r in (first[i], second[i])]
        assert rows[0] == rows[1], i
        for key, value in first[i].trace.items():
            np.testing.assert_array_equal(second[i].trace[key], value, err_msg=f"trial {i}: {key}")


def test_on_demand_frames_are_the_frames_the_env_draws():
    from fdl.deploy.frames import on_demand_frames
    from sim import Command, make_env
    from sim.recorder import RecorderConfig

    config = RecorderConfig.with_image_size(32).env
    eager, lazy = make_env("usb_insertion", cameras=True, config=config), None
    try:
        lazy = on_demand_frames(make_env("usb_insertion", cameras=True, config=config))
        renders = []
        draw = lazy.cameras.rig.render
        lazy.cameras.rig.render = lambda data: renders.append(1) or draw(data)
        a, b = eager.reset(seed=3), lazy.reset(seed=3)
        hold = Command(a["tcp_pos"].copy(), a["tcp_rot"].copy(), a["gripper"].copy())
        frame_ticks, stale = [], None
        for tick in range(25):
            assert ("images" in a) == ("images" in b)
            if "images" in a:
                frame_ticks.append(tick)
                assert sorted(b["images"]) == sorted(a["images"]) and "external" in b["images"]
                if tick % 2 == 0:  # read every other frame: the frame the eager env drew
                    for name, image in a["images"].items():
                        np.testing.assert_array_equal(b["images"][name], image)
                else:
                    stale = b["images"]
            a, b = eager.step(hold), lazy.step(hold)
        assert frame_ticks == [0, 4, 7, 10, 14, 17, 20, 24]
        # only the frames read were drawn
        assert len(renders) == sum(t % 2 == 0 for t in frame_ticks)
        with pytest.raises(RuntimeError, match="before the env steps"):
            stale["external"]
    finally:
        eager.close()
        if lazy is not None:
            lazy.close()
