"""ImplicitRDP (fdl.methods.implicit_rdp: slow_fast, chunk_data, regeneration): causality to the
bit, the re-generation within a chunk, the virtual-target regularization and its targets."""

import math

import numpy as np
import pytest
import torch

from fdl.config import ConfigError, compose
from fdl.conventions.timing import ChunkForceStream
from fdl.deploy.executor import ExecutorConfig
from fdl.deploy.loop import AgentConfig, run_episode, teacher_period_ticks
from fdl.deploy.policy import Policy
from fdl.evaluate.specs import chunk_sampler
from fdl.methods import METHODS
from fdl.methods.implicit_rdp.chunk_data import virtual_targets, wrench_streams
from fdl.methods.implicit_rdp.regeneration import Regeneration
from fdl.methods.implicit_rdp.slow_fast import ImplicitRDP
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import random_batch
from fdl.stages.agnostic import load_teacher
from sim.controller import ImpedanceGains
from sim.recorder import RecorderConfig, record_episode

pytestmark = pytest.mark.usefixtures("one_torch_thread")
INSTRUCTION = "insert the usb plug into the port"
CAMERAS = ("external", "wrist")


def tiny_policy(n_arms: int = 1, horizon: int = 8, steps: int = 3) -> ImplicitRDP:
    """An untrained ImplicitRDP (a real network's velocity field) with a fitted normalizer."""
    torch.manual_seed(0)
    cfg = compose(
        [
            "smoke",
            "baselines/implicit_rdp",
        ],  # the smoke profile's widths, whose kernels are batch-invariant
        [f"model.horizon={horizon}", f"flow.sample_steps={steps}"],
    )
    vocab = InstructionTokenizer.from_instructions([INSTRUCTION]).vocab
    model = ImplicitRDP.from_config(cfg, vocab, n_arms=n_arms, n_cameras=len(CAMERAS)).eval()
    batch = random_batch(
        model,
        8,
        image_size=32,
        history=model.stream.length,
        generator=torch.Generator().manual_seed(5),
    )
    model.normalizer.fit(
        batch["state"], batch["actions"].flatten(0, 1), batch["force"].flatten(0, 1)
    )
    return model


def inputs(model: ImplicitRDP, b: int = 2, seed: int = 0):
    x = random_batch(
        model,
        b,
        image_size=32,
        history=model.stream.length,
        generator=torch.Generator().manual_seed(seed),
    )
    prefix = model.encode_prefix(x["images"], x["tokens"], x["token_mask"])
    eps = torch.randn(
        b, model.horizon, model.action_dim, generator=torch.Generator().manual_seed(seed + 1)
    )
    return x, prefix, eps


@pytest.mark.parametrize("n_arms", [1, 2])
def test_a_step_is_independent_of_the_force_after_it_bit_for_bit(n_arms):
    model = tiny_policy(n_arms)
    x, prefix, eps = inputs(model)
    force, mask = x["force"], torch.ones_like(x["force_mask"])
    tau = torch.full((2,), 0.6)
    velocity = model.velocity(prefix, x["state"], force, mask, eps, tau)
    chunk = model.sample(prefix, x["state"], (force, mask), eps)
    for s in (0, 3, model.horizon - 2):
        later = force.clone()
        later[:, int(model.step_ends[s]) + 1 :] += 5.0 * torch.randn_like(
            later[:, int(model.step_ends[s]) + 1 :]
        )
        v = model.velocity(prefix, x["state"], later, mask, eps, tau)
        c = model.sample(prefix, x["state"], (later, mask), eps)
        assert torch.equal(v[:, : s + 1], velocity[:, : s + 1]) and torch.equal(
            c[:, : s + 1], chunk[:, : s + 1]
        ), s
        # the later steps do read that force
        assert not torch.allclose(c[:, s + 1 :], chunk[:, s + 1 :]), s
    # an action step does not read the later noisy actions either (causal action tokens)
    noisy = eps.clone()
    noisy[:, 4:] += 1.0
    v = model.velocity(prefix, x["state"], force, mask, noisy, tau)
    assert torch.equal(v[:, :4], velocity[:, :4]) and not torch.allclose(v[:, 4:], velocity[:, 4:])
    # the step's own force reaches it: the last sample a token reads changes that step
    own = force.clone()
    own[:, int(model.step_ends[3])] += 5.0
    assert torch.equal(model.sample(prefix, x["state"], (own, mask), eps)[:, :3], chunk[:, :3])
    assert not torch.allclose(model.sample(prefix, x["state"], (own, mask), eps)[:, 3], chunk[:, 3])


def test_the_force_stream_grid_and_each_tokens_last_sample():
    stream = ChunkForceStream(0.1, 50, 30.0, 100.0)
    assert stream.length == 10 + 163 + 1 and stream.lead_s == pytest.approx(1.63)
    grid = stream.grid(np.array([0.5]))[0]
    assert grid[0] == pytest.approx(0.4) and grid[stream.history_samples] == pytest.approx(0.5)
    steps = 0.5 + np.arange(50) / 30.0
    ends = stream.step_ends
    assert np.all(grid[ends] <= steps + 1e-9) and np.all(
        grid[np.minimum(ends + 1, stream.length - 1)][:-1] > steps[:-1]
    )
    with pytest.raises(ValueError, match="whole samples"):
        ChunkForceStream(0.105, 50, 30.0, 100.0)


@pytest.fixture(scope="module")
def episode():
    return record_episode(
        "usb_insertion", seed=0, config=RecorderConfig.with_image_size(16)
    ).episode


def test_the_training_stream_is_the_recorded_wrench_over_the_chunks_window(episode):
    stream = ChunkForceStream(0.1, 50, 30.0, 100.0)
    t = np.asarray(episode["images/time"], float)[[0, 20, -1]]
    values, mask = wrench_streams(episode, t, stream)
    assert values.shape == (3, stream.length, 6) and mask.shape == (3, stream.length)
    times, wrench = episode["wrench/time"], episode["wrench/estimated"][:, 0]
    grid = stream.grid(t)
    # left padding
    assert not mask[0, : stream.history_samples].any() and mask[0, stream.history_samples :].all()
    inside = np.flatnonzero(grid[1] <= times[-1])
    for i in inside[
        ::17
    ]:  # the sample at or before each grid point: teacher forcing over the chunk's window
        np.testing.assert_allclose(
            values[1, i], wrench[np.searchsorted(times, grid[1, i] + 1e-6) - 1], rtol=1e-6
        )
    # past the episode: the last sample held
    np.testing.assert_allclose(values[2, -1], wrench[-1], rtol=1e-6)


def test_virtual_targets_explain_the_commanded_pose_in_contact(episode):
    """x_vt = x - K^-1 w is the impedance spring's rest pose: in contact the expert's
    command; K = inf gives x."""
    gains = ImpedanceGains()
    stream = ChunkForceStream(0.1, 1, 30.0, 100.0)
    times = np.asarray(episode["wrench/time"], float)
    pos0, rot0 = (
        episode["proprio/tcp_pos"][:1],
        episode["proprio/tcp_rot"][:1],
    )  # one fixed reference state
    vt = virtual_targets(
        episode,
        times,
        np.repeat(pos0, len(times), 0),
        np.repeat(rot0, len(times), 0),
        stream,
        gains.translational,
        gains.rotational,
    )[:, 0]
    x = virtual_targets(
        episode,
        times,
        np.repeat(pos0, len(times), 0),
        np.repeat(rot0, len(times), 0),
        stream,
        math.inf,
        math.inf,
    )[:, 0]
    idx = np.searchsorted(episode["action/time"], times + 1e-6) - 1
    command = episode["action/pos"][idx, 0] - pos0[0]
    force = np.linalg.norm(episode["wrench/estimated"][:, 0, :3], axis=-1)
    contact = force > 3.0
    assert contact.sum() > 50
    miss_vt = np.median(np.linalg.norm(vt[contact, :3] - command[contact], axis=-1))
    miss_x = np.median(np.linalg.norm(x[contact, :3] - command[contact], axis=-1))
    assert miss_vt < 0.5 * miss_x
    measured = (
        episode["proprio/tcp_pos"][np.searchsorted(episode["proprio/time"], times + 1e-6) - 1, 0]
        - pos0[0]
    )
    np.testing.assert_allclose(x[:, :3], measured, atol=1e-6)
    # the config's K is the controller's
    assert gains.translational == compose([]).model.implicit_rdp.stiffness_translation
    assert gains.rotational == compose([]).model.implicit_rdp.stiffness_rotation


def test_the_virtual_target_regularization_is_computed_and_trained():
    model = tiny_policy().train()
    x, _, _ = inputs(model, b=4, seed=3)
    x["virtual_target"] = torch.randn(
        4, model.horizon, model.pose_dim, generator=torch.Generator().manual_seed(4)
    )
    x["force_mask"] = torch.ones_like(x["force_mask"])
    first = model.losses(x, torch.Generator().manual_seed(0))[1]
    first.backward()
    # it reaches the force encoder through the tokens
    assert model.force_encoder.inp.weight.grad.abs().sum() > 0
    # and only the state/force side (tokens never read the actions)
    assert model.action_in.weight.grad is None
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for step in range(80):
        optimizer.zero_grad()
        flow, virtual = model.losses(x, torch.Generator().manual_seed(step))
        (flow + virtual).backward()
        optimizer.step()
    assert virtual.item() < 0.3 * first.item()


def policy_of(model: ImplicitRDP, sampler: Regeneration | None = None) -> Policy:
    row = METHODS["implicit_rdp"]
    return Policy(
        row.name,
        model,
        ExecutorConfig(**row.executor),
        row.reference_mode,
        cameras=CAMERAS,
        image_size=32,
        history_s=0.1,
        control_hz=100.0,
        sampler=sampler or Regeneration(),
    )


def observation(t: float, rng) -> dict:
    return {
        "time": t,
        "tcp_pos": np.array([[0.4, 0.0, 0.3]]),
        "tcp_rot": np.eye(3)[None],
        "gripper": np.array([0.5]),
        "images": {c: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for c in CAMERAS},
    }


def test_regeneration_keeps_the_steps_whose_force_was_measured():
    model = tiny_policy(horizon=12)
    policy, rng = policy_of(model), np.random.default_rng(0)
    history = policy.history()
    assert history.length == model.stream.length
    eps = torch.randn(
        1, model.horizon, model.action_dim, generator=torch.Generator().manual_seed(1)
    )
    for tick in range(11):  # 100 ms of history before the chunk starts at t = 0.1 s
        history.append(tick / 100, rng.normal(size=(1, 6)))
    original = policy.reference(0.1, observation(0.1, rng), INSTRUCTION, history, eps)
    chunks = {0.1: original.chunk}
    for tick in range(11, 40):
        history.append(tick / 100, 5.0 * rng.normal(size=(1, 6)))
        if tick in (17, 24, 39):
            again = policy.regenerate(tick / 100, history)
            assert again.query_time == 0.1 and torch.equal(again.state_pos, original.state_pos)
            chunks[tick / 100] = again.chunk
    measured = {
        t: int(np.sum(0.1 + np.arange(model.horizon) / 30.0 <= t + 1e-9)) for t in chunks
    }  # steps measured
    times = sorted(chunks)
    for earlier, later in zip(times[:-1], times[1:], strict=True):
        n = measured[
            earlier
        ]  # the steps whose force samples were all measured at the earlier re-generation
        assert torch.equal(chunks[later][:n], chunks[earlier][:n]), (earlier, later)
        assert not torch.allclose(
            chunks[later][n : measured[later]], chunks[earlier][n : measured[later]]
        )
    assert not policy.regenerates_at(0.1 + model.stream.lead_s)  # the chunk's last step has passed
    fresh = policy_of(model).replica()
    with pytest.raises(RuntimeError, match="chunk query first"):
        fresh.regenerate(0.2, fresh.history())


def test_regenerations_of_a_batch_are_each_their_own():
    model = tiny_policy(horizon=12)
    base, rng = policy_of(model), np.random.default_rng(2)
    replicas = [base.replica() for _ in range(3)]
    histories, alone = [], []
    for i, p in enumerate(replicas):
        h = p.history()
        for tick in range(20):
            h.append(tick / 100, (i + 1) * rng.normal(size=(1, 6)))
        eps = torch.randn(
            1, model.horizon, model.action_dim, generator=torch.Generator().manual_seed(i)
        )
        p.reference(0.1, observation(0.1, rng), INSTRUCTION, h, eps)
        histories.append(h)
        alone.append(p.regenerate(0.19, h).chunk)
    batched = base.regenerate_batch(replicas, [(0.19, h) for h in histories])
    for r, a in zip(
        batched, alone, strict=True
    ):  # a batched call rounds differently from a batch-1 call
        torch.testing.assert_close(r.chunk, a, rtol=0, atol=1e-5)


def test_the_episode_loop_regenerates_between_chunk_queries_at_the_latency_ratio():
    from test_agent import FakeEnv

    class Frames32(FakeEnv):
        def _obs(self):
            obs = super()._obs()
            if "images" in obs:
                obs["images"] = {c: np.zeros((32, 32, 3), np.uint8) for c in CAMERAS}
            return obs

    model = tiny_policy(horizon=12)
    policy = policy_of(model, chunk_sampler(compose([]), "implicit_rdp"))
    config = AgentConfig(reference_latency_s=0.19, direct_latency_s=0.5, time_limit_s=1.0)
    # not direct_latency_s
    assert config.teacher_latency_s(False, policy.latency_factor) == pytest.approx(0.19 * 0.0678)
    result = run_episode(Frames32(), policy, config, seed=3, trace=True)
    ref, age = result.trace["reference_id"], result.trace["cache_age_s"]
    assert result.reference_queries == 5  # a new chunk every 0.2 s
    assert result.regenerations == 100 // 2 - 5  # every second tick (13 ms outlasts one) is a call
    starts = np.flatnonzero(np.diff(ref) > 0) + 1
    # each result used 13 ms after its tick
    assert ref[0] == -1 and starts[0] == 2 and set(np.diff(starts)) == {2}
    # the chunk of t = 0.2 s from 0.213 s on
    assert age[21] == pytest.approx(0.21) and age[22] == pytest.approx(0.02)
    assert teacher_period_ticks(config, True, policy.sampler) == 20


def test_a_stage_1_checkpoint_loads_the_policy_and_it_trains_in_stage_1_alone(tmp_path):
    from fdl.training import ensure

    model = tiny_policy()
    path = tmp_path / "last.ckpt"
    torch.save(
        {
            "teacher_spec": model.spec(),
            "fdl_stage": 1,
            "state_dict": {f"teacher.{k}": v for k, v in model.state_dict().items()},
        },
        path,
    )
    loaded = load_teacher(path)
    x, prefix, eps = inputs(model)
    assert isinstance(loaded, ImplicitRDP) and torch.equal(
        loaded.sample(prefix, x["state"], (x["force"], x["force_mask"]), eps),
        model.sample(prefix, x["state"], (x["force"], x["force_mask"]), eps),
    )
    with pytest.raises(ValueError, match="no force-agnostic mode"):
        load_teacher(path, require_agnostic=True)
    with pytest.raises(ValueError, match="no force-agnostic mode"):
        model.sample(prefix, x["state"], (x["force"], x["force_mask"]), eps, mode="agnostic")
    with pytest.raises(ConfigError, match="trains in stage 1 alone"):
        ensure("stage2", compose(["smoke", "baselines/implicit_rdp"], [f"run.root={tmp_path}"]))
