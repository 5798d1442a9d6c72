"""Real-time chunking (Black et al. 2025) on a directly executed teacher: the committed
prefix and its soft mask.

    settings = RtcSettings(max_guidance=5.0, mask="exp", chunk_hz=30.0)
    target, weights = guidance(previous, t_k, pos_k, rot_k, normalizer, n_arms, horizon, settings)
    policy = Policy(..., sampler=RealTimeChunking(settings=settings))
        # the rtc method's chunk sampler

While query k runs, the arm keeps executing the previous chunk: its steps that fall inside the
inference delay are committed, and the new chunk should agree with them and, less and less, with the
rest of the overlap. The previous chunk (relative to its own S_{k-1}) is read at the new chunk's
step times t_k + i / f_A as the executor reads it (fdl.conventions.timing.interpolate_chunk) and
re-expressed relative to S_k (fdl.conventions.layout.reexpress). The delay is estimated as the
authors do on a robot, by the previous query's own (r_{k-1} - t_{k-1}). Weights over the new chunk's
H steps: 1 for the d = ceil(delay f_A) committed steps, then over the rest of the overlap (the O
steps the previous chunk still covers) the authors' exponential decay c (e^c - 1) / (e - 1),
c = (O - i) / (O - d + 1) (mask "exp"), a linear ramp c ("linear") or 0 ("hard": the committed steps
alone); 0 where the previous chunk has no step. The teacher then samples with
fdl.models.flow.guided_euler_sample. Without a previous chunk (the first query) the
sampler is the plain one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from fdl.conventions.normalizer import Normalizer
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.inputs import state_pose
from fdl.deploy.reference import previous_chunk_at
from fdl.models.prefix import Prefix

MASKS = ("exp", "linear", "hard")
NOT_IN_REALTIME = (
    "real-time chunking (method rtc) guides each teacher query towards the previous chunk, which "
    "the real-time teacher server does not keep: deploy another method"
)


@dataclass(frozen=True)
class RtcSettings:
    """deploy.rtc_* : the guidance weight clip beta (authors: 5), the mask schedule,
    and the chunk rate."""

    max_guidance: float = 5.0
    mask: str = "exp"
    chunk_hz: float = 30.0  # chunk step rate f_A (data.image_hz)
    # a guided query's cost over a plain one's (fdl bench deploy): scales its latency
    latency_factor: float = 1.0

    def __post_init__(self):
        if self.mask not in MASKS:
            raise ValueError(f"deploy.rtc_mask must be one of {MASKS}, got {self.mask!r}")
        if not (self.max_guidance >= 0 and self.chunk_hz > 0 and self.latency_factor >= 1):
            raise ValueError(
                f"RTC needs max_guidance >= 0, chunk_hz > 0 and latency_factor >= 1, got {self}"
            )


def mask_weights(horizon: int, delay_steps: int, overlap: int, mask: str) -> torch.Tensor:
    """(H,) soft mask: 1 on the first min(d, overlap) steps, the schedule's decay up to
    `overlap`, 0 after."""
    i = torch.arange(horizon, dtype=torch.float64)
    d, overlap = min(delay_steps, overlap), max(overlap, 0)
    c = ((overlap - i) / (overlap - d + 1)).clamp(0.0, 1.0)
    decay = {
        "exp": c * torch.expm1(c) / math.expm1(1.0),
        "linear": c,
        "hard": torch.zeros(horizon, dtype=torch.float64),
    }
    w = torch.where(i < d, torch.ones_like(i), decay[mask])
    return torch.where(i < overlap, w, torch.zeros_like(i))


def guidance(
    previous,
    t_k: float,
    pos_k: torch.Tensor,
    rot_k: torch.Tensor,
    normalizer: Normalizer,
    n_arms: int,
    horizon: int,
    settings: RtcSettings,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(target (H, 10A), weights (H,)) for query k from the previous reference (a CachedReference:
    its ready time gives the delay; fdl.deploy.reference.previous_chunk_at reads it)."""
    seen = previous_chunk_at(
        previous, t_k, pos_k, rot_k, normalizer, n_arms, horizon, settings.chunk_hz
    )
    return seen.chunk, mask_weights(horizon, seen.delay_steps, seen.overlap, settings.mask).float()


@dataclass(frozen=True, kw_only=True)
class RealTimeChunking(ChunkSampler):
    """The rtc method's sampler: every query after an episode's first is guided towards its previous
    chunk, one row at a time as at batch 1 (each row its own episode's committed prefix); latency
    scaled by the guidance's cost."""

    settings: RtcSettings = RtcSettings()
    not_in_realtime: str | None = NOT_IN_REALTIME

    def __post_init__(self):
        object.__setattr__(self, "latency_factor", float(self.settings.latency_factor))

    def check(self, policy) -> None:
        if not policy.direct:
            raise ValueError(
                f"method {policy.name!r}: real-time chunking guides directly executed chunks "
                "(direct_chunks)"
            )

    def sample(self, policy, policies, queries, prefix, state, force, eps, mode):
        rows = []
        for i, (p, (t, obs, *_)) in enumerate(zip(policies, queries, strict=True)):
            row_force = None if force is None else (force[0][i : i + 1], force[1][i : i + 1])
            rows.append(
                self._guided(
                    p,
                    Prefix(prefix.tokens[i : i + 1], prefix.mask[i : i + 1]),
                    state[i : i + 1],
                    row_force,
                    eps[i : i + 1],
                    mode,
                    t,
                    obs,
                )
            )
        return torch.cat(rows)

    def _guided(self, p, prefix, state, force, eps, mode, t: float, obs: dict) -> torch.Tensor:
        """The chunk (1, H, Da) guided towards p's previous chunk; the plain sampler for an
        episode's first query."""
        previous = p.executor.references.peek(t)
        if previous is None:
            return p.teacher.sample(prefix, state, force, eps, mode)
        target, weights = guidance(
            previous, t, *state_pose(obs), p.normalizer, p.n_arms, p.horizon, self.settings
        )
        return p.teacher.sample_guided(
            prefix,
            state,
            force,
            eps,
            mode,
            target[None].to(p.device),
            weights[None].to(p.device),
            self.settings.max_guidance,
        )
