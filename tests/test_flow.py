"""Flow matching (docs/architecture.md sec. 4): tau distribution, interpolation identities, masked
loss, Euler sampling."""

import math

import pytest
import torch
from omegaconf import OmegaConf

from fdl.config import compose
from fdl.config.schema import FlowConfig
from fdl.models.flow import (
    euler_sample,
    flow_loss,
    masked_mse,
    noisy_actions,
    sample_tau,
    target_velocity,
)
from fdl.models.temporal_teacher import TemporalTeacher, random_batch

FLOW = OmegaConf.structured(FlowConfig)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_tau_range_mean_and_reproducibility():
    tau = sample_tau(20000, FLOW, torch.Generator().manual_seed(0))
    assert tau.shape == (20000,)
    assert float(tau.min()) >= FLOW.tau_min and float(tau.max()) < 1.0
    # Beta(1.5, 1) has mean 0.6, scaled into (0.001, 1)
    assert abs(float(tau.mean()) - (0.001 + 0.999 * 0.6)) < 0.01
    # CDF of Beta(a, 1) is x^a: the median of the unscaled sample is 0.5^(1/1.5)
    raw = (tau - 0.001) / 0.999
    assert abs(float(raw.median()) - 0.5 ** (1 / 1.5)) < 0.01
    again = sample_tau(20000, FLOW, torch.Generator().manual_seed(0))
    assert torch.equal(tau, again)
    assert not torch.equal(tau, sample_tau(20000, FLOW, torch.Generator().manual_seed(1)))


def test_tau_general_beta_uses_the_generator_and_leaves_the_global_rng_alone():
    cfg = OmegaConf.merge(FLOW, {"beta_a": 2.0, "beta_b": 3.0, "tau_min": 0.1})
    state = torch.random.get_rng_state()
    a = sample_tau(20000, cfg, torch.Generator().manual_seed(3))
    assert torch.equal(torch.random.get_rng_state(), state)
    assert torch.equal(a, sample_tau(20000, cfg, torch.Generator().manual_seed(3)))
    assert float(a.min()) >= 0.1 and float(a.max()) < 1.0
    assert abs(float(a.mean()) - (0.1 + 0.9 * 2.0 / 5.0)) < 0.01


def test_interpolation_and_target_identities():
    g = torch.Generator().manual_seed(0)
    actions, eps = (
        torch.randn(4, 5, 10, generator=g, dtype=torch.float64),
        torch.randn(4, 5, 10, generator=g, dtype=torch.float64),
    )
    u = target_velocity(actions, eps)
    assert torch.equal(u, eps - actions)
    assert torch.equal(noisy_actions(actions, eps, torch.ones(4, dtype=torch.float64)), eps)
    assert torch.equal(noisy_actions(actions, eps, torch.zeros(4, dtype=torch.float64)), actions)
    tau = torch.tensor([0.1, 0.4, 0.7, 0.95], dtype=torch.float64)
    x = noisy_actions(actions, eps, tau)
    assert torch.allclose(
        x, tau[:, None, None] * eps + (1 - tau[:, None, None]) * actions, atol=1e-15
    )
    # straight path, velocity u
    assert torch.allclose(x, actions + tau[:, None, None] * u, atol=1e-14)
    x2 = noisy_actions(actions, eps, tau + 0.01)
    assert torch.allclose((x2 - x) / 0.01, u, atol=1e-10)


def test_masked_mse_ignores_padded_steps():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(2, 4, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    mask = torch.tensor([[True, True, True, False], [True, False, False, False]])
    expected = ((pred - target) ** 2)[mask].mean()
    assert torch.allclose(masked_mse(pred, target, mask), expected)
    pred2 = pred.clone()
    pred2[~mask] = 1e6
    assert torch.equal(masked_mse(pred2, target, mask), masked_mse(pred, target, mask))


@pytest.mark.parametrize("steps", [1, 4, 10])
def test_euler_with_the_true_velocity_recovers_the_actions(steps):
    g = torch.Generator().manual_seed(steps)
    actions = torch.randn(3, 6, 10, generator=g, dtype=torch.float64)
    eps = torch.randn(3, 6, 10, generator=g, dtype=torch.float64)
    seen = []

    def straight(x, tau):  # the straight-line velocity u = eps - A
        seen.append(float(tau[0]))
        assert tau.shape == (3,)
        return eps - actions

    assert torch.allclose(euler_sample(straight, eps, steps), actions, atol=1e-12, rtol=0)
    assert seen == pytest.approx([1 - i / steps for i in range(steps)])
    # the conditional field (x - A) / tau of the same path also lands exactly on A
    out = euler_sample(lambda x, tau: (x - actions) / tau[:, None, None], eps, steps)
    assert torch.allclose(out, actions, atol=1e-12, rtol=0)


def test_flow_loss_is_seeded_and_agnostic_mode_never_reads_the_force():
    cfg = compose(
        ["smoke"],
        [
            "model.d_model=16",
            "model.horizon=4",
            "model.vision_channels=[4,8]",
            "model.tcn.channels=8",
            "model.max_instruction_tokens=4",
        ],
    )
    torch.manual_seed(0)
    teacher = TemporalTeacher.from_config(
        cfg, ["[PAD]", "[UNK]", "insert", "plug"], n_arms=1, n_cameras=2
    )
    batch = random_batch(teacher, 2, image_size=16, generator=torch.Generator().manual_seed(0))
    a = flow_loss(teacher, batch, "conditioned", torch.Generator().manual_seed(5))
    b = flow_loss(teacher, batch, "conditioned", torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and math.isfinite(a.detach().item())
    batch["force"] = torch.full_like(batch["force"], float("nan"))
    # force unused: no error
    flow_loss(teacher, batch, "agnostic", torch.Generator().manual_seed(5))
    with pytest.raises(ValueError, match="NaN"):
        flow_loss(teacher, batch, "conditioned", torch.Generator().manual_seed(5))
