"""Training-time real-time chunking (fdl.methods.rtc_trained): delays as the schedule draws them,
committed steps out of the loss, the committed prefix reproduced exactly at deployment, a plain
sampler where nothing is committed, and a loss that falls in a tiny overfit."""

import types
import unittest.mock

import numpy as np
import pytest
import torch

from fdl.config import compose
from fdl.methods.rtc_trained.prefix_conditioning import (
    PLAIN_FRACTION,
    PrefixTeacher,
    committed_steps,
    delay_steps,
    prefix_flow_loss,
    prefix_times,
)
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import random_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")
PREFIX_MODULE = "fdl.methods.rtc_trained.prefix_conditioning"
HZ = 30.0


def tiny(steps: int = 3, horizon: int = 8) -> PrefixTeacher:
    torch.manual_seed(0)
    cfg = compose(
        ["smoke", "baselines/rtc_trained"],
        [
            "model.d_model=16",
            "model.n_heads=2",
            f"model.horizon={horizon}",
            "model.vision_channels=[4,8]",
            "model.tcn.channels=8",
            "data.image_size=16",
            f"flow.sample_steps={steps}",
        ],
    )
    vocab = InstructionTokenizer.from_instructions(["insert the usb plug into the port"]).vocab
    return PrefixTeacher.from_config(cfg, vocab, n_arms=1, n_cameras=len(cfg.data.cameras))


def schedule(**changes):
    base = dict(
        latency_mean_s=0.19, latency_jitter_s=0.02, latency_min_s=0.05, latency_extra_max_s=0.0
    )
    return types.SimpleNamespace(**{**base, **changes})


def test_delays_are_the_schedules_latencies_in_chunk_steps():
    g = torch.Generator().manual_seed(0)
    # ceil(0.19 * 30)
    assert delay_steps(5, schedule(latency_jitter_s=0.0), HZ, 8, g).tolist() == [6] * 5
    assert (
        delay_steps(
            3, schedule(latency_mean_s=0.06, latency_jitter_s=0.0, latency_min_s=0.1), HZ, 8, g
        ).tolist()
        == [3] * 3
    )  # clipped below at latency_min: ceil(0.1 * 30)
    d = delay_steps(4000, schedule(), HZ, 8, g)
    # ceil(30 L), L ~ N(0.19, 0.02)
    assert set(d.tolist()) <= {4, 5, 6, 7} and 5.7 < d.double().mean().item() < 6.7
    # never the whole chunk
    assert delay_steps(100, schedule(latency_mean_s=2.0), HZ, 8, g).max().item() == 7


def test_the_loss_leaves_the_committed_steps_out():
    teacher = tiny()
    batch = random_batch(teacher, 6, image_size=16, generator=torch.Generator().manual_seed(1))
    batch["action_mask"] = torch.ones_like(batch["action_mask"])
    sched = schedule(latency_mean_s=0.1, latency_jitter_s=0.05)

    def loss(poison: float) -> torch.Tensor:
        real = teacher.output

        def output(
            prefix, state, force, mask, x, times, mode
        ):  # the committed steps' velocity made arbitrary
            out = real(prefix, state, force, mask, x, times, mode)
            committed = (times == 0)[..., None]
            return out._replace(
                velocity=torch.where(committed, out.velocity + poison, out.velocity)
            )

        teacher.output = output
        try:
            return prefix_flow_loss(teacher, batch, torch.Generator().manual_seed(2), sched, HZ)
        finally:
            del teacher.output

    assert torch.equal(loss(0.0), loss(1e3))
    # the committed steps get flow time 0 (clean inputs), the others the sample's tau
    tau, d = torch.tensor([0.25, 0.75]), torch.tensor([2, 0])
    assert prefix_times(tau, d, 4).tolist() == [[0.0, 0.0, 0.25, 0.25], [0.75, 0.75, 0.75, 0.75]]


def test_a_deployed_chunk_reproduces_the_committed_prefix_exactly():
    teacher = tiny(steps=4).eval()
    x = random_batch(teacher, 3, image_size=16, generator=torch.Generator().manual_seed(3))
    prefix = teacher.encode_prefix(x["images"], x["tokens"], x["token_mask"])
    g = torch.Generator().manual_seed(4)
    eps = torch.randn(3, teacher.horizon, teacher.action_dim, generator=g)
    committed = torch.randn(3, teacher.horizon, teacher.action_dim, generator=g)
    d = torch.tensor([0, 3, 6])
    force = (x["force"], x["force_mask"])
    chunk = teacher.sample_with_prefix(prefix, x["state"], force, eps, "conditioned", committed, d)
    for i, n in enumerate(d.tolist()):
        assert torch.equal(chunk[i, :n], committed[i, :n])
        assert not torch.equal(chunk[i, n:], committed[i, n:])
    plain = teacher.sample(prefix, x["state"], force, eps, "conditioned")
    # nothing committed: the plain sampler's chunk (to float rounding: per-step flow times run
    # other kernel shapes)
    torch.testing.assert_close(chunk[0], plain[0], rtol=0, atol=1e-5)


def test_a_share_of_the_training_samples_commits_nothing():
    d = torch.full((4000,), 6)
    plain = committed_steps(d, torch.Generator().manual_seed(0)) == 0
    assert abs(plain.double().mean().item() - PLAIN_FRACTION) < 0.03
    assert set(committed_steps(d, torch.Generator().manual_seed(1)).tolist()) == {0, 6}


def _overfit(plain_fraction: float):
    """A tiny teacher after 60 steps of prefix_flow_loss on 4 samples; (its first loss, the
    batch's final loss, its final loss when nothing is committed)."""
    teacher = tiny()
    batch = random_batch(teacher, 4, image_size=16, generator=torch.Generator().manual_seed(5))
    optimizer = torch.optim.Adam(teacher.parameters(), lr=3e-3)
    sched, first = schedule(), None
    with unittest.mock.patch(f"{PREFIX_MODULE}.PLAIN_FRACTION", plain_fraction):
        for step in range(60):
            g = torch.Generator().manual_seed(step % 4)
            loss = prefix_flow_loss(teacher, batch, g, sched, HZ)
            first = loss.item() if first is None else first
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        final = prefix_flow_loss(teacher, batch, torch.Generator().manual_seed(0), sched, HZ)
    with unittest.mock.patch(f"{PREFIX_MODULE}.PLAIN_FRACTION", 1.0):
        plain = [
            prefix_flow_loss(teacher, batch, torch.Generator().manual_seed(s), sched, HZ).item()
            for s in range(4)
        ]
    return first, final.item(), float(np.mean(plain))


def test_prefix_conditioning_learns_and_plain_sampling_with_it_in_a_tiny_overfit():
    first, final, plain = _overfit(PLAIN_FRACTION)
    assert final < 0.5 * first
    # an episode's first query samples plainly: without plain samples that stays unlearned
    assert plain < 0.75 * _overfit(0.0)[2]


def test_the_policy_commits_what_executes_while_its_query_runs():
    from fdl.deploy.executor import ExecutorConfig
    from fdl.deploy.policy import Policy
    from fdl.deploy.reference import previous_chunk_at
    from fdl.methods import METHODS
    from fdl.methods.rtc_trained.committed_prefix import CommittedPrefix

    teacher = tiny(
        steps=3, horizon=12
    ).eval()  # 12 steps at 30 Hz: the chunk of t = 0 still covers 6 at t = 0.2
    batch = random_batch(teacher, 8, image_size=16, generator=torch.Generator().manual_seed(6))
    teacher.normalizer.fit(
        batch["state"], batch["actions"].flatten(0, 1), batch["force"].flatten(0, 1)
    )
    row = METHODS["rtc_trained"]
    policy = Policy(
        row.name,
        teacher,
        ExecutorConfig(**row.executor),
        row.reference_mode,
        cameras=("external", "wrist"),
        image_size=16,
        history_s=0.1,
        control_hz=100.0,
        sampler=CommittedPrefix(chunk_hz=HZ),
    )
    rng = np.random.default_rng(0)

    def obs(t, x):
        return {
            "time": t,
            "tcp_pos": np.array([[x, 0.0, 0.3]]),
            "tcp_rot": np.eye(3)[None],
            "gripper": np.array([0.5]),
            "images": {
                c: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) for c in ("external", "wrist")
            },
        }

    history = policy.history()
    history.append(0.0, rng.normal(size=(1, 6)))
    eps = [
        torch.randn(
            1, teacher.horizon, teacher.action_dim, generator=torch.Generator().manual_seed(k)
        )
        for k in (7, 8)
    ]
    first = policy.reference(
        0.0, obs(0.0, 0.40), "insert the usb plug into the port", history, eps[0]
    )
    # a 0.19 s query: 6 steps of the next chunk committed
    policy.executor.submit_reference(first, ready_time=0.19)
    for tick in range(1, 21):
        history.append(tick / 100, rng.normal(size=(1, 6)))
    second = policy.reference(
        0.2, obs(0.2, 0.41), "insert the usb plug into the port", history, eps[1]
    )
    seen = previous_chunk_at(
        policy.executor.references.peek(0.2),
        0.2,
        *[torch.from_numpy(a) for a in (np.array([[0.41, 0.0, 0.3]]), np.eye(3)[None])],
        policy.normalizer,
        1,
        teacher.horizon,
        HZ,
    )
    assert (seen.delay_steps, seen.overlap) == (6, 6)
    # the steps executing during the query, exactly
    assert torch.equal(second.chunk[:6], seen.chunk[:6].double())
    assert not torch.equal(second.chunk[6:], seen.chunk[6:].double())  # the rest is the network's
    assert policy.latency_factor == 1.0  # no guidance: a plain query's latency
