"""The rtc_trained method's deployment: each query continues the previous chunk's committed steps.

    policy = Policy(..., sampler=CommittedPrefix(chunk_hz=30.0))

For each query after an episode's first, the previous reference as the query sees it
(fdl.deploy.reference.previous_chunk_at) gives the steps that execute while the query runs, d of
them (the previous query's own delay, in chunk steps); the network holds them clean and samples the
rest (PrefixTeacher.sample_with_prefix), one network call for the batch. No guidance: the
latency is a plain query's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.inputs import state_pose
from fdl.deploy.reference import previous_chunk_at


@dataclass(frozen=True, kw_only=True)
class CommittedPrefix(ChunkSampler):
    """Queries conditioned on the previous chunk's committed steps (see the module doc)."""

    chunk_hz: float = 30.0
    not_in_realtime: str | None = (
        "training-time RTC (method rtc_trained) conditions each teacher query on the "
        "previous chunk, which the real-time teacher server does not keep: deploy "
        "another method"
    )

    def check(self, policy) -> None:
        if not policy.direct or not hasattr(policy.teacher, "sample_with_prefix"):
            raise ValueError(
                f"method {policy.name!r}: training-time RTC executes a prefix-trained teacher's "
                "chunks directly (model.architecture=rtc_trained, direct_chunks)"
            )

    def sample(self, policy, policies, queries, prefix, state, force, eps, mode):
        b, h, _ = eps.shape
        committed = torch.zeros_like(eps)
        d = torch.zeros(b, dtype=torch.long)
        for i, (p, (t, obs, *_)) in enumerate(zip(policies, queries, strict=True)):
            previous = p.executor.references.peek(t)
            if previous is not None:
                seen = previous_chunk_at(
                    previous, t, *state_pose(obs), p.normalizer, p.n_arms, h, self.chunk_hz
                )
                d[i] = min(seen.delay_steps, seen.overlap, h - 1)
                committed[i] = seen.chunk.to(eps.device, eps.dtype)
        return policy.teacher.sample_with_prefix(prefix, state, force, eps, mode, committed, d)
