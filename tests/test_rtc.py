"""Real-time chunking (fdl.methods.rtc.guidance, fdl.models.flow.guided_euler_sample): guidance,
mask, committed prefix."""

import math

import pytest
import torch

from fdl.config import compose
from fdl.conventions.layout import PER_ARM
from fdl.conventions.normalizer import Normalizer
from fdl.deploy.reference import CachedReference
from fdl.methods.rtc.guidance import RtcSettings, guidance, mask_weights
from fdl.models.flow import guided_euler_sample
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher, random_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_teacher(steps: int = 3) -> TemporalTeacher:
    """A small untrained force-conditioned teacher (its velocity field is a real network's)."""
    torch.manual_seed(0)
    cfg = compose(
        ["smoke"],
        [
            "model.d_model=16",
            "model.n_heads=2",
            "model.horizon=6",
            "model.vision_channels=[4,8]",
            "model.tcn.channels=8",
            "data.image_size=16",
            f"flow.sample_steps={steps}",
        ],
    )
    vocab = InstructionTokenizer.from_instructions(["insert the usb plug into the port"]).vocab
    return TemporalTeacher.from_config(cfg, vocab, n_arms=1, n_cameras=len(cfg.data.cameras)).eval()


def _conditioned(teacher, b=1):
    x = random_batch(teacher, b, image_size=16, generator=torch.Generator().manual_seed(0))
    prefix = teacher.encode_prefix(x["images"], x["tokens"], x["token_mask"])
    return prefix, x["state"], (x["force"], x["force_mask"])


def test_zero_guidance_is_the_plain_sampler_bit_for_bit():
    teacher = tiny_teacher()
    prefix, state, force = _conditioned(teacher)
    eps = torch.randn(
        1, teacher.horizon, teacher.action_dim, generator=torch.Generator().manual_seed(0)
    )
    target, weights = torch.randn_like(eps), torch.ones(1, teacher.horizon)
    plain = teacher.sample(prefix, state, force, eps, "conditioned")
    assert torch.equal(
        teacher.sample_guided(prefix, state, force, eps, "conditioned", target, weights, 0.0), plain
    )


def test_the_guided_chunk_matches_the_committed_prefix_where_the_plain_one_does_not():
    teacher = tiny_teacher(steps=10)
    prefix, state, force = _conditioned(teacher)
    g = torch.Generator().manual_seed(1)
    eps = torch.randn(1, teacher.horizon, teacher.action_dim, generator=g)
    target = torch.randn(1, teacher.horizon, teacher.action_dim, generator=g)
    weights = mask_weights(teacher.horizon, 2, 4, "exp").float()[
        None
    ]  # 2 committed steps, overlap of 4
    plain = teacher.sample(prefix, state, force, eps, "conditioned")
    guided = teacher.sample_guided(prefix, state, force, eps, "conditioned", target, weights, 5.0)
    err_plain = (plain[0, :2] - target[0, :2]).abs().max()
    err_guided = (guided[0, :2] - target[0, :2]).abs().max()
    assert err_plain > 0.5 and err_guided < 0.25 * err_plain
    # outside the overlap the guidance only acts through the network: far less change than
    # on the committed steps
    assert (guided[0, 4:] - plain[0, 4:]).abs().mean() < (guided[0, :2] - plain[0, :2]).abs().mean()


def test_the_guided_sampler_checks_its_inputs():
    eps = torch.zeros(1, 4, 3)
    with pytest.raises(ValueError, match="weights"):
        guided_euler_sample(lambda x, tau: x, eps, 10, eps, torch.ones(1, 3), 5.0)
    with pytest.raises(ValueError, match="guidance weight"):
        guided_euler_sample(lambda x, tau: x, eps, 10, eps, torch.ones(1, 4), -1.0)


def test_the_mask_follows_the_authors_schedule():
    w = mask_weights(10, 3, 7, "exp")
    assert torch.equal(w[:3], torch.ones(3)) and torch.equal(w[7:], torch.zeros(3))
    c = (7 - 3) / (7 - 3 + 1)
    assert w[3].item() == pytest.approx(c * math.expm1(c) / math.expm1(1.0))
    assert torch.all(w[3:7].diff() < 0)  # decaying over the overlap
    assert torch.equal(
        mask_weights(10, 3, 7, "hard"), torch.tensor([1.0] * 3 + [0.0] * 7, dtype=torch.float64)
    )
    assert torch.equal(
        mask_weights(10, 6, 2, "linear")[:3], torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    )


def test_the_committed_target_is_the_previous_chunk_at_the_new_steps_re_expressed_at_the_new_state():  # noqa: E501
    n_arms, h, hz = 1, 8, 30.0
    norm = Normalizer(PER_ARM, PER_ARM, 6)
    norm.fit(torch.randn(64, PER_ARM), torch.randn(64, PER_ARM) * 0.01, torch.randn(64, 6))
    chunk = torch.randn(h, PER_ARM, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    pos = torch.zeros(1, 3, dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64)[None]
    previous = CachedReference(
        id=0,
        chunk=chunk,
        state_pos=pos,
        state_rot=rot,
        query_time=0.0,
        ready_time=0.1,
        context=None,
    )
    t_k = 2 / hz  # two chunk steps later
    target, weights = guidance(previous, t_k, pos, rot, norm, n_arms, h, RtcSettings(chunk_hz=hz))
    # same state: step i + 2
    torch.testing.assert_close(target[: h - 2].double(), chunk[2:], atol=1e-5, rtol=0)
    assert weights[:3].tolist() == [1.0, 1.0, 1.0]  # ceil(0.1 s * 30 Hz) = 3 committed steps
    assert weights[h - 2 :].tolist() == [0.0, 0.0]  # beyond the previous chunk's last step
    moved = guidance(
        previous,
        t_k,
        pos + torch.tensor([[0.01, 0.0, 0.0]], dtype=torch.float64),
        rot,
        norm,
        n_arms,
        h,
        RtcSettings(chunk_hz=hz),
    )[0]
    shift = (norm.unnormalize_actions(moved.double()) - norm.unnormalize_actions(target.double()))[
        :, 0
    ]
    torch.testing.assert_close(
        shift, torch.full((h,), -0.01, dtype=torch.float64), atol=1e-6, rtol=0
    )


def test_rtc_is_simulated_with_its_guidance_overhead_and_reads_its_settings_from_the_config():
    from fdl.deploy.loop import AgentConfig
    from fdl.evaluate.specs import chunk_sampler

    cfg = compose(["smoke"], ["deploy.rtc_latency_factor=2.0", "deploy.additional_latency_s=0.1"])
    sampler = chunk_sampler(cfg, "rtc")
    settings = sampler.settings
    assert (settings.max_guidance, settings.mask, sampler.latency_factor) == (5.0, "exp", 2.0)
    assert sampler.not_in_realtime and not sampler.own_latency and sampler.regen_every_ticks is None
    agent = AgentConfig.from_run_config(cfg)
    assert agent.teacher_latency_s(True, sampler.latency_factor) == pytest.approx(0.19 * 2.0 + 0.1)
    with pytest.raises(ValueError, match="rtc_mask"):
        RtcSettings(mask="cosine")
