"""Flow matching as in pi0 (docs/architecture.md sec. 4, paper Eq. 5-6).

tau ~ Beta(beta_a, beta_b) scaled into (tau_min, 1): tau = tau_min + (1 - tau_min) * Beta sample.
x_tau = tau * eps + (1 - tau) * A, target velocity u = eps - A, loss = MSE over the valid chunk
steps (action_mask) and all channels. tau = 1 is pure noise, tau = 0 the action chunk; sampling
integrates Euler from tau = 1 to 0 starting at a caller-supplied eps.

    loss = flow_loss(model, batch, mode, generator)          # model: TemporalTeacher-like
    loss, hidden = flow_terms(model, batch, mode, generator)
        # and the action tokens' hidden states (B, H, d)
    loss = flow_matching_loss(lambda x, tau: v(x, tau), actions, action_mask, flow_cfg, generator)
    chunk = euler_sample(lambda x, tau: v(x, tau), eps, steps)
    chunk = guided_euler_sample(v, eps, steps, target, weights, max_guidance)
        # real-time chunking (inpainting)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch


def _beta(n: int, a: float, b: float, generator: torch.Generator | None, device) -> torch.Tensor:
    if a <= 0 or b <= 0:
        raise ValueError(f"flow.beta_a and flow.beta_b must be positive, got {a}, {b}")
    if b == 1.0:  # Beta(a, 1) has CDF x^a: exact inverse-CDF sampling, generator-driven
        return torch.rand(n, generator=generator, device=device).pow(1.0 / a)
    if a == 1.0:
        return 1.0 - torch.rand(n, generator=generator, device=device).pow(1.0 / b)
    dist = torch.distributions.Beta(torch.tensor(float(a)), torch.tensor(float(b)))
    if generator is None:
        return dist.sample((n,)).to(device)
    seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device).item())
    with torch.random.fork_rng(devices=[]):  # the CPU RNG only, restored afterwards
        torch.default_generator.manual_seed(seed)
        return dist.sample((n,)).to(device)


def sample_tau(
    n: int, flow_cfg, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """(n,) flow times in [tau_min, 1): tau_min + (1 - tau_min) * Beta(beta_a, beta_b)."""
    t_min = float(flow_cfg.tau_min)
    if not 0.0 <= t_min < 1.0:
        raise ValueError(f"flow.tau_min must be in [0, 1), got {t_min}")
    return t_min + (1.0 - t_min) * _beta(
        n, float(flow_cfg.beta_a), float(flow_cfg.beta_b), generator, device
    )


def noisy_actions(actions: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_tau = tau * eps + (1 - tau) * A for (B, H, D) chunks and (B,) times."""
    t = tau[:, None, None]
    return t * eps + (1.0 - t) * actions


def target_velocity(actions: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """u = eps - A (d x_tau / d tau along the straight path)."""
    return eps - actions


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the valid steps (mask (B, H) True) and all channels of
    (B, H, D) tensors."""
    if mask.shape != pred.shape[:2]:
        raise ValueError(
            f"action_mask {tuple(mask.shape)} does not match the chunk {tuple(pred.shape)}"
        )
    w = mask.to(pred.dtype)[..., None]
    return ((pred - target).square() * w).sum() / (w.sum() * pred.shape[-1]).clamp_min(1.0)


def _noise_and_time(actions: torch.Tensor, flow_cfg, generator: torch.Generator | None):
    """eps (B, H, D), then tau (B,), drawn from `generator` in that order (every flow
    loss draws them so)."""
    eps = torch.randn(
        actions.shape, generator=generator, device=actions.device, dtype=actions.dtype
    )
    return eps, sample_tau(actions.shape[0], flow_cfg, generator, actions.device).to(actions.dtype)


class FlowTerms(NamedTuple):
    loss: torch.Tensor  # the flow-matching MSE
    # (B, H, d) the action tokens' final hidden states of the same pass (auxiliary heads)
    hidden: torch.Tensor


def flow_matching_loss(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    actions: torch.Tensor,
    action_mask: torch.Tensor,
    flow_cfg,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The flow-matching loss of velocity_fn(x_tau (B, H, D), tau (B,)) on demonstrated chunks
    (B, H, D), mask (B, H).

    eps, then tau, are drawn from `generator` (the global RNG if None) before
    velocity_fn is called."""
    eps, tau = _noise_and_time(actions, flow_cfg, generator)
    v = velocity_fn(noisy_actions(actions, eps, tau), tau)
    return masked_mse(v, target_velocity(actions, eps), action_mask)


def flow_loss(
    model,
    batch: dict[str, torch.Tensor],
    mode: str,
    generator: torch.Generator | None = None,
    prefix=None,
) -> torch.Tensor:
    """The flow-matching loss of `model` (encode_prefix/output/flow_cfg) on a batch, in mode
    conditioned|agnostic.

    eps and tau are drawn from `generator` (the global RNG if None). In mode "agnostic" the batch's
    wrench history is not given to the model (it is unavailable by definition).
    `prefix` skips encoding.
    """
    return flow_terms(model, batch, mode, generator, prefix).loss


def flow_terms(
    model,
    batch: dict[str, torch.Tensor],
    mode: str,
    generator: torch.Generator | None = None,
    prefix=None,
) -> FlowTerms:
    """`flow_loss` and the hidden states of its forward pass (the same draws of eps and tau)."""
    actions = batch["actions"]
    eps, tau = _noise_and_time(actions, model.flow_cfg, generator)
    if prefix is None:
        prefix = model.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    if mode == "agnostic":
        force, force_mask = None, None
    else:
        force, force_mask = batch["force"], batch["force_mask"]
    out = model.output(
        prefix, batch["state"], force, force_mask, noisy_actions(actions, eps, tau), tau, mode
    )
    return FlowTerms(
        masked_mse(out.velocity, target_velocity(actions, eps), batch["action_mask"]), out.hidden
    )


def euler_sample(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], eps: torch.Tensor, steps: int
) -> torch.Tensor:
    """Integrate dx/dtau = v(x, tau) from tau = 1 (x = eps) to tau = 0 in `steps` equal Euler steps.

    velocity_fn(x (B, H, D), tau (B,)) -> (B, H, D). Step i evaluates at tau_i = 1 - i / steps.
    """
    if steps < 1:
        raise ValueError(f"flow.sample_steps must be >= 1, got {steps}")
    x, dt = eps, 1.0 / steps
    for i in range(steps):
        tau = torch.full((eps.shape[0],), 1.0 - i * dt, device=eps.device, dtype=eps.dtype)
        x = x - dt * velocity_fn(x, tau)
    return x


def guided_euler_sample(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    eps: torch.Tensor,
    steps: int,
    target: torch.Tensor,
    weights: torch.Tensor,
    max_guidance: float,
) -> torch.Tensor:
    """euler_sample guided towards `target` where `weights` > 0: real-time chunking's inpainting
    (Black et al. 2025).

    target (B, H, D) the actions already committed (and, with decaying weight, the rest of the
    previous chunk); weights (B, H) in [0, 1], the soft mask. At every step the denoised estimate
    A1 = x - tau v(x, tau) is pulled towards the target by the vector-Jacobian product
    g = (dA1/dx)^T (W (target - A1)) (pseudo-inverse guidance), v <- v - w(tau) g with
    w = min(max_guidance, tau / ((1 - tau) r^2)), r^2 = tau^2 / (tau^2 + (1 - tau)^2), the authors'
    weight in this module's time (tau = 1 noise). max_guidance = 0 is euler_sample, bit for bit.
    Needs gradients through velocity_fn (run it outside torch.no_grad); returns a detached chunk.
    """
    if steps < 1:
        raise ValueError(f"flow.sample_steps must be >= 1, got {steps}")
    if not max_guidance >= 0.0:
        raise ValueError(f"the guidance weight must be >= 0, got {max_guidance}")
    if target.shape != eps.shape or weights.shape != eps.shape[:2]:
        raise ValueError(
            f"target must be {tuple(eps.shape)} and weights {tuple(eps.shape[:2])}, got "
            f"{tuple(target.shape)} and {tuple(weights.shape)}"
        )
    x, dt, w = eps.detach(), 1.0 / steps, weights[..., None].to(eps.dtype)
    for i in range(steps):
        tau_value = 1.0 - i * dt
        tau = torch.full((eps.shape[0],), tau_value, device=eps.device, dtype=eps.dtype)
        if max_guidance == 0.0:
            with torch.no_grad():
                v = velocity_fn(x, tau)
        else:
            with torch.enable_grad():
                x_in = x.detach().requires_grad_(True)
                v = velocity_fn(x_in, tau)
                denoised = x_in - tau_value * v
                (g,) = torch.autograd.grad(denoised, x_in, grad_outputs=w * (target - denoised))
            r2 = tau_value**2 / (tau_value**2 + (1.0 - tau_value) ** 2)
            weight = (
                max_guidance
                if tau_value >= 1.0
                else min(max_guidance, tau_value / ((1.0 - tau_value) * r2))
            )
            v = v.detach() - weight * g
        x = x - dt * v
    return x.detach()
