"""How a policy's teacher queries become chunks: the extension point of the methods
that sample differently.

    sampler = ChunkSampler()     # the plain sampler: teacher.sample, one query per reference period
    policy = Policy(..., sampler=RealTimeChunking(settings))
        # a method's own (fdl.methods.rtc, implicit_rdp)

A method that changes how chunks are drawn (guided towards the previous chunk, re-generated within
itself) subclasses ChunkSampler in its own package and overrides what it changes; the policy
(fdl.deploy.policy) and the loop (fdl.deploy.loop) call only these members, so the core names no
such method. A sampler is frozen and picklable (it rides in a PolicySpec to the worker processes);
per-episode state lives on each policy replica (`policy.sampler_state`, reset with the episode).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True, kw_only=True)
class ChunkSampler:
    """The plain sampler. Members a method's sampler may override:

    latency_factor      a query's simulated latency relative to a plain forward pass
    own_latency         True: latency_factor x deploy.reference_latency_s even for a direct policy
                        (never deploy.direct_latency_s)
    chunk_period_s      None: queries every deploy.reference_period_s; else this period
    regen_every_ticks   None: no re-generation; else re-generations between
                        queries on every n-th tick
    not_in_realtime     None, or why the real-time runtime (fdl.runtime) cannot run this sampler
    check(policy)       a ValueError when the policy cannot run this sampler
    sample(...)         the chunks (N, H, Da) of N queries;
    keep(...): what a re-generation needs of a chunk
    regenerates_at(policy, t), regenerate_batch(policies, queries)
    """

    latency_factor: float = 1.0
    own_latency: bool = False
    chunk_period_s: float | None = None
    regen_every_ticks: int | None = None
    not_in_realtime: str | None = None

    def check(self, policy) -> None:
        """Raise a ValueError naming the method when `policy` cannot run this sampler
        (the plain one: any)."""

    def sample(
        self,
        policy,
        policies: list,
        queries: list[tuple],
        prefix,
        state: torch.Tensor,
        force,
        eps: torch.Tensor,
        mode: str,
    ) -> torch.Tensor:
        """(N, H, Da) chunks of the N queries (t, obs, instruction, history, eps) of `policies`
        (replicas of `policy`), from the batched prefix, state (N, Ds), force input (or None) and
        noise (N, H, Da)."""
        return policy.teacher.sample(prefix, state, force, eps, mode)

    def keep(
        self,
        policy,
        prefix,
        state: torch.Tensor,
        eps: torch.Tensor,
        t: float,
        pos: torch.Tensor,
        rot: torch.Tensor,
    ) -> None:
        """After `policy`'s reference of a query at t (its batch-1 prefix, state (1, Ds), noise (1,
        H, Da) and absolute S_k): keep what a later re-generation needs in policy.sampler_state (the
        plain one: nothing)."""

    def regenerates_at(self, policy, t: float) -> bool:
        """Whether `policy` re-generates its current chunk at t (the plain sampler never does)."""
        return False

    def regenerate_batch(self, policy, policies: list, queries: list[tuple]) -> list:
        """The re-generations (t, history) of `policies` in one network call: a
        list of Reference."""
        raise RuntimeError(f"policy {policy.name!r} does not re-generate its chunks")
