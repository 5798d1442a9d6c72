"""ImplicitRDP's deployment (slow_fast): a chunk re-generated within itself as
wrench samples arrive.

    settings = RegenerationSettings(latency_ratio=0.0678, chunk_period_s=0.2, every_ticks=1)
    chunk = ChunkInputs(prefix, state, eps, query_time, state_pos, state_rot)
        # cached when a chunk starts
    policy = Policy(..., sampler=Regeneration(settings=settings))
        # the implicit_rdp method's chunk sampler

A chunk query (on an image frame, every `chunk_period_s`) encodes the slow tokens, the frame's
images and instruction (the prefix) and the state S_k, and draws the chunk's noise eps_k; all three
are cached (ChunkInputs). Between chunk queries the policy re-generates that chunk from the cache:
the wrench stream of the chunk (fdl.conventions.timing.ChunkForceStream, from t_k - T_F to its last
step) extended by every sample measured since t_k, the not yet measured rest holding the latest
sample, sampled with the same eps_k and Euler steps. The sampler is deterministic and the network
causal, so every step whose force samples were already measured at the previous (re-)generation
comes out bit for bit as before: the steps already executed keep their values, and only the steps
whose force was still being measured change. Each result is a Reference with the chunk's t_k and
S_k, executed directly like the Temporal Teacher's chunks (the executor interpolates the
latest ready one at t).

Rates and latency (fdl.deploy.loop). Chunk queries and re-generations share one serial inference
process, whose every call is simulated to take latency_ratio x deploy.reference_latency_s (the
paper's measured forward pass, 12.86 ms against the reference action's 189.7 ms: 13 ms at 0.19 s;
plus deploy.additional_latency_s and the jitter, like any teacher query). A re-generation starts on
every `every_ticks`-th control tick when the process is free and the chunk's last step lies ahead:
at 13 ms a call outlasts one 10 ms tick, so with every_ticks = 1 the chunk is re-generated on every
second tick, 50 Hz, within its 100 Hz wrench stream. `fdl bench deploy` measures what a chunk query
and a re-generation cost here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from fdl.conventions.timing import TIME_EPS
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.inputs import stack_rows
from fdl.deploy.reference import Reference
from fdl.models.prefix import Prefix

NOT_IN_REALTIME = (
    "ImplicitRDP (method implicit_rdp) re-generates its chunk between teacher queries, which the "
    "real-time teacher server does not do: deploy another method"
)


@dataclass(frozen=True, kw_only=True)
class RegenerationSettings:
    """deploy.implicit_rdp_*: the latency ratio, the chunk period and the
    re-generation tick stride."""

    latency_ratio: float = 0.0678  # 12.86 / 189.7
    chunk_period_s: float = 0.2
    every_ticks: int = 1

    def __post_init__(self):
        if not (
            0 < self.latency_ratio <= 1
            and math.isfinite(self.chunk_period_s)
            and self.chunk_period_s > 0
            and int(self.every_ticks) >= 1
        ):
            raise ValueError(
                f"ImplicitRDP's deployment needs 0 < latency_ratio <= 1, chunk_period_s > 0 and "
                f"every_ticks >= 1, got {self}"
            )


@dataclass(frozen=True, eq=False)
class ChunkInputs:
    """What a chunk query caches for the re-generations of its chunk (batch 1 tensors)."""

    prefix: Prefix  # (1, N, d) the slow visual-language tokens
    state: torch.Tensor  # (1, Ds) normalized S_k
    eps: torch.Tensor  # (1, H, Da) the chunk's noise
    query_time: float  # t_k
    state_pos: torch.Tensor  # (A, 3) absolute S_k, float64
    state_rot: torch.Tensor  # (A, 3, 3)


@dataclass(frozen=True, kw_only=True)
class Regeneration(ChunkSampler):
    """The implicit_rdp method's sampler: plain chunk queries every settings.chunk_period_s, each
    chunk's inputs kept (ChunkInputs in policy.sampler_state), re-generated from them in between
    (see the module doc); every call's latency is settings.latency_ratio of the
    reference latency."""

    settings: RegenerationSettings = RegenerationSettings()
    own_latency: bool = True
    not_in_realtime: str | None = NOT_IN_REALTIME

    def __post_init__(self):
        s = self.settings
        object.__setattr__(self, "latency_factor", float(s.latency_ratio))
        object.__setattr__(self, "chunk_period_s", float(s.chunk_period_s))
        object.__setattr__(self, "regen_every_ticks", int(s.every_ticks))

    def check(self, policy) -> None:
        if policy.stream is None or not policy.direct:
            raise ValueError(
                f"method {policy.name!r}: re-generation within a chunk executes an ImplicitRDP "
                "policy's chunks directly (direct_chunks)"
            )

    def keep(self, policy, prefix, state, eps, t, pos, rot) -> None:
        policy.sampler_state = ChunkInputs(prefix, state, eps, float(t), pos, rot)

    def regenerates_at(self, policy, t: float) -> bool:
        """A chunk, and its last step still ahead (its wrench stream ends there)."""
        chunk = policy.sampler_state
        return chunk is not None and t < chunk.query_time + policy.stream.lead_s - TIME_EPS

    def regenerate_batch(self, policy, policies, queries) -> list[Reference]:
        """Each chunk re-generated at t from its cached slow inputs and noise and the wrench
        measured so far, one network call; each is what its policy gives alone up
        to float rounding."""
        for p, (t, _) in zip(policies, queries, strict=True):
            if not self.regenerates_at(p, t):
                raise RuntimeError(
                    f"policy {policy.name!r} has no chunk to re-generate at t={t}: a chunk query "
                    "first, within its steps"
                )
        chunks = [p.sampler_state for p in policies]
        inputs = [
            p.force_input(c.query_time, h)
            for p, c, (_, h) in zip(policies, chunks, queries, strict=True)
        ]
        force = tuple(stack_rows([x[i] for x in inputs]).to(policy.device) for i in range(2))
        prefix = Prefix.cat([c.prefix for c in chunks]) if len(chunks) > 1 else chunks[0].prefix
        state, eps = stack_rows([c.state for c in chunks]), stack_rows([c.eps for c in chunks])
        with torch.no_grad():
            out = policy.teacher.sample(prefix, state, force, eps, "conditioned").cpu()
        return [
            Reference(out[i].double(), c.state_pos, c.state_rot, c.query_time)
            for i, c in enumerate(chunks)
        ]
