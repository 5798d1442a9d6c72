"""Training-time real-time chunking (Black, Ren, Equi, Levine 2025, arXiv 2512.05964) on
the Temporal Teacher.

    d = delay_steps(n, cfg.schedule, chunk_hz, horizon, generator)
        # (n,) committed steps per sample
    loss = prefix_flow_loss(teacher, batch, generator, cfg.schedule, chunk_hz)
        # training (draws its own d)
    chunk = teacher.sample_with_prefix(prefix, state, force, eps, mode, committed, d)   # deployment

In training each sample draws an inference delay from the stage-3 schedule's latency distribution
(the delays the student's schedule replay trains on: clip(N(latency_mean, latency_jitter),
latency_min) + U(0, latency_extra_max)), d = ceil(delay f_A) chunk steps; its first d steps are
given clean (flow time 0 in this project's convention, tau = 1 being noise) and left out of the
loss, the rest are noised at the sample's tau as usual, so the network learns to continue a
committed prefix. A share PLAIN_FRACTION of the samples commits nothing (d = 0): an episode's first
query has no previous chunk and samples plainly, which a network that only ever saw prefixes does
not learn (its plain chunks then miss the demonstrations by centimetres, and every episode starts
from one). At deployment the first d steps of each query are the previous chunk's steps that
execute while it runs (fdl.deploy.reference.previous_chunk_at), held clean at every Euler step; no
guidance, so a query costs what a plain one does. An episode's first query samples plainly.
"""

from __future__ import annotations

import torch

from fdl.models.flow import euler_sample, masked_mse, sample_tau, target_velocity
from fdl.models.prefix import Prefix
from fdl.models.temporal_teacher import TemporalTeacher

PLAIN_FRACTION = 0.25  # training samples without a committed prefix (see the module doc)


def delay_steps(
    n: int, schedule, chunk_hz: float, horizon: int, generator: torch.Generator | None
) -> torch.Tensor:
    """(n,) int64 committed steps d = ceil(latency f_A), latency drawn as the schedule
    draws it, d < horizon."""
    latency = float(schedule.latency_mean_s) + float(schedule.latency_jitter_s) * torch.randn(
        n, generator=generator, dtype=torch.float64
    )
    latency = latency.clamp_min(float(schedule.latency_min_s))
    if float(schedule.latency_extra_max_s) > 0:
        latency = latency + float(schedule.latency_extra_max_s) * torch.rand(
            n, generator=generator, dtype=torch.float64
        )
    d = torch.ceil(latency * chunk_hz - 1e-9).long()
    return d.clamp(0, horizon - 1)


def committed_steps(d: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """(n,) the delays d with a share PLAIN_FRACTION of them (drawn from `generator`) set to 0."""
    plain = torch.rand(d.shape, generator=generator, dtype=torch.float64) < PLAIN_FRACTION
    return torch.where(plain, torch.zeros_like(d), d)


def prefix_times(tau: torch.Tensor, d: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B, H) flow times: 0 (clean) on each sample's first d steps, its tau on the rest."""
    committed = torch.arange(horizon, device=tau.device)[None, :] < d.to(tau.device)[:, None]
    return torch.where(committed, torch.zeros_like(tau)[:, None], tau[:, None])


def prefix_flow_loss(
    model,
    batch: dict[str, torch.Tensor],
    generator: torch.Generator | None,
    schedule,
    chunk_hz: float,
    prefix: Prefix | None = None,
) -> torch.Tensor:
    """The flow-matching loss (conditioned mode) with each sample's first d steps committed: clean
    in the input, left out of the loss. eps, tau, d (delay_steps), then which samples commit
    nothing (PLAIN_FRACTION, committed_steps) are drawn from `generator` before the model runs."""
    actions = batch["actions"]
    b, h = actions.shape[:2]
    eps = torch.randn(
        actions.shape, generator=generator, device=actions.device, dtype=actions.dtype
    )
    tau = sample_tau(b, model.flow_cfg, generator, actions.device).to(actions.dtype)
    d = committed_steps(delay_steps(b, schedule, chunk_hz, h, generator), generator)
    d = d.to(actions.device)
    times = prefix_times(tau, d, h)
    if prefix is None:
        prefix = model.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    x = times[..., None] * eps + (1.0 - times[..., None]) * actions
    out = model.output(
        prefix, batch["state"], batch["force"], batch["force_mask"], x, times, "conditioned"
    )
    free = batch["action_mask"] & (torch.arange(h, device=actions.device)[None, :] >= d[:, None])
    return masked_mse(out.velocity, target_velocity(actions, eps), free)


class PrefixTeacher(TemporalTeacher):
    """The Temporal Teacher trained with committed prefixes: `sample_with_prefix` continues a
    committed chunk start."""

    @torch.no_grad()
    def sample_with_prefix(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_history: tuple[torch.Tensor, torch.Tensor] | None,
        eps: torch.Tensor,
        mode: str,
        committed: torch.Tensor,
        d: torch.Tensor,
    ) -> torch.Tensor:
        """A chunk (B, H, Da) whose first d[b] steps are committed[b]'s exactly: Euler from x = eps
        with those steps held at the committed actions (flow time 0) at every step."""
        force, force_mask = (None, None) if force_history is None else force_history
        b, h = eps.shape[:2]
        token = self.force_token(force, force_mask, mode, b)
        held = (torch.arange(h, device=eps.device)[None, :] < d.to(eps.device)[:, None])[..., None]
        committed = committed.to(eps.dtype)

        def velocity(x, tau):
            x = torch.where(held, committed, x)
            times = prefix_times(tau, d, h)
            v = self.velocity_with_token(prefix, state, token, x, times, mode == "agnostic")
            return torch.where(held, torch.zeros_like(v), v)  # committed steps do not move

        return torch.where(
            held,
            committed,
            euler_sample(
                velocity, torch.where(held, committed, eps), int(self.flow_cfg.sample_steps)
            ),
        )
