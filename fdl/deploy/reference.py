"""The reference cache of asynchronous deployment (docs/architecture.md sec. 4
"Executor", paper Sec. III-E).

    ref = Reference(chunk (H, 10A), state_pos (A, 3), state_rot (A, 3, 3), query_time=t_k,
        context=Prefix | None)
    cache = ReferenceCache(n_arms=A)
    rid = cache.submit(ref, ready_time=r_k)        # usable from r_k on, never before
    cache.latest(t) -> CachedReference | None    # the most recently STARTED reference with r_k <= t
    seen = previous_chunk_at(previous, t_k, pos_k, rot_k, normalizer, n_arms, horizon, chunk_hz)
        # by query k

A reference is the force-agnostic teacher's chunk queried at t_k from the state S_k: the chunk in
normalized coordinates relative to S_k (fdl.conventions.layout, fdl.conventions.normalizer), S_k
itself as absolute (pos, rot) and the pooled prefix E_bar_k with its mask (the student's context;
None for the baselines that execute chunks directly). It becomes usable at its ready time
r_k = t_k + latency_k.

Selection is the rule of schedule replay (fdl.data.schedule.select_query), so deployment sees the
references training saw: at time t the cache answers the most recently started reference whose ready
time is <= t (TIME_EPS tolerance). A newer reference therefore replaces an older one exactly at its
own ready time; a reference that started earlier than one already ready is stale and is never
returned (with serial teacher queries this cannot happen; with overlapping queries it can).

Clock. The cache is told the time by its callers (`latest(t)` advances it); time never goes back,
and a reference may not be submitted with a ready time already in the past (it would change what
earlier ticks should have seen). References that can never be selected again are dropped; a student
query that paired itself with one keeps its own handle (CachedReference), so dropping
never breaks a pairing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from fdl.conventions.layout import PER_ARM, reexpress
from fdl.conventions.normalizer import Normalizer
from fdl.conventions.timing import TIME_EPS, interpolate_chunk
from fdl.models.prefix import Prefix


@dataclass(frozen=True, eq=False)
class Reference:
    """One completed force-agnostic reference query k (A arms, H chunk steps).

    chunk       (H, 10A) normalized relative action chunk w.r.t. S_k (step j is the command
                for t_k + (j-1)/f_A)
    state_pos   (A, 3) absolute position of S_k (arm base frame, m)
    state_rot   (A, 3, 3) absolute rotation of S_k
    query_time  t_k (s, episode time)
    context     pooled prefix E_bar_k: tokens (1, N, d_E) or (N, d_E), mask alike, bool (student
                context); None when no student is run (direct execution of chunks)
    noise       eps_k (1, H, Da), the query's noise (what an oracle re-queries the
                teacher with), or None
    """

    chunk: torch.Tensor
    state_pos: torch.Tensor
    state_rot: torch.Tensor
    query_time: float
    context: Prefix | None = None
    noise: torch.Tensor | None = None

    @property
    def horizon(self) -> int:
        return int(self.chunk.shape[0])


@dataclass(frozen=True, eq=False)
class CachedReference:
    """A submitted reference with its id (submission order) and ready time r_k. Tensors are
    float64 on the CPU."""

    id: int
    chunk: torch.Tensor  # (H, 10A) float64, normalized, relative to S_k
    state_pos: torch.Tensor  # (A, 3) float64
    state_rot: torch.Tensor  # (A, 3, 3) float64
    query_time: float  # t_k
    ready_time: float  # r_k >= t_k
    context: Prefix | None  # tokens (1, N, d_E), mask (1, N) bool, or None
    noise: torch.Tensor | None = None  # eps_k (1, H, Da), or None

    def ready_at(self, t: float) -> bool:
        return self.ready_time <= t + TIME_EPS


def _check_reference(ref: Reference, n_arms: int) -> None:
    a = n_arms
    shapes = {
        "chunk": (ref.chunk, 2, PER_ARM * a),
        "state_pos": (ref.state_pos, None, (a, 3)),
        "state_rot": (ref.state_rot, None, (a, 3, 3)),
    }
    for name, (x, ndim, shape) in shapes.items():
        if not torch.is_tensor(x):
            raise TypeError(f"Reference.{name} must be a torch tensor, got {type(x).__name__}")
        if ndim is not None:  # the chunk: (H, 10A), H >= 1
            if x.ndim != 2 or x.shape[1] != shape or x.shape[0] < 1:
                raise ValueError(
                    f"Reference.chunk must be (H, {shape}) with H >= 1 for {a} arm(s), got "
                    f"{tuple(x.shape)}"
                )
        elif tuple(x.shape) != shape:
            raise ValueError(
                f"Reference.{name} must be {shape} for {a} arm(s), got {tuple(x.shape)}"
            )
        if not bool(torch.isfinite(x).all()):
            raise ValueError(
                f"Reference.{name} contains NaN or inf: the teacher query produced an unusable "
                "reference"
            )
    if not math.isfinite(float(ref.query_time)):
        raise ValueError(f"Reference.query_time must be finite, got {ref.query_time}")


def _check_context(context: Prefix | None) -> Prefix | None:
    if context is None:
        return None
    tokens, mask = context.tokens, context.mask
    if tokens.ndim == 2:
        tokens, mask = tokens[None], mask[None]
    if tokens.ndim != 3 or tokens.shape[0] != 1 or tuple(mask.shape) != tuple(tokens.shape[:2]):
        raise ValueError(
            "Reference.context must hold tokens (N, d_E) or (1, N, d_E) and a mask of their "
            f"first axes, got tokens {tuple(context.tokens.shape)} and mask "
            f"{tuple(context.mask.shape)}"
        )
    if mask.dtype != torch.bool or not bool(mask.any()):
        raise ValueError("Reference.context.mask must be bool with at least one valid token")
    if not bool(torch.isfinite(tokens).all()):
        raise ValueError("Reference.context tokens contain NaN or inf")
    return Prefix(tokens.detach(), mask)


class ReferenceCache:
    """Submitted references, answering "which reference is latest at t" under the clock
    (see the module doc)."""

    def __init__(self, n_arms: int):
        if int(n_arms) < 1:
            raise ValueError(f"n_arms must be >= 1, got {n_arms}")
        self.n_arms = int(n_arms)
        self.reset()

    def reset(self) -> None:
        """Forget every reference and the clock (a new episode)."""
        self._entries: list[CachedReference] = []  # in submission (= start) order
        self._next_id = 0
        self._now = -math.inf
        self._last_query_time = -math.inf

    @property
    def now(self) -> float:
        """The latest time this cache has been told (-inf before the first)."""
        return self._now

    def advance(self, t: float) -> None:
        """Move the clock to t (t >= the current time, TIME_EPS tolerance) and drop references never
        selectable again."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        if t < self._now - TIME_EPS:
            raise ValueError(f"the clock went back: t={t} after t={self._now}")
        self._now = max(self._now, t)
        current = self._select(self._now)
        if (
            current is not None
        ):  # anything that started before the current one can never be selected again
            self._entries = [
                e for e in self._entries if e.id >= current.id
            ]  # ids follow the start order

    def submit(self, reference: Reference, ready_time: float) -> int:
        """Add reference k, usable from `ready_time` = r_k on; returns its id (0, 1, ...
        in submission order).

        References must be submitted in order of their query times t_k, and r_k >= t_k. r_k may lie
        in the future (the loop computed the chunk and simulates the latency) but not
        before the current time.
        """
        _check_reference(reference, self.n_arms)
        t_k, r_k = float(reference.query_time), float(ready_time)
        if not math.isfinite(r_k):
            raise ValueError(f"ready_time must be finite, got {ready_time}")
        if r_k < t_k - TIME_EPS:
            raise ValueError(
                f"a reference cannot be ready (r_k={r_k}) before its query started (t_k={t_k})"
            )
        if t_k < self._last_query_time - TIME_EPS:
            raise ValueError(
                f"references must be submitted in the order their queries started: t_k={t_k} after "
                f"t_k={self._last_query_time}"
            )
        if r_k < self._now - TIME_EPS:
            raise ValueError(
                f"ready_time r_k={r_k} lies before the current time {self._now}: submit a "
                "reference no later than it becomes ready"
            )
        entry = CachedReference(
            id=self._next_id,
            chunk=reference.chunk.detach().to("cpu", torch.float64).clone(),
            state_pos=reference.state_pos.detach().to("cpu", torch.float64).clone(),
            state_rot=reference.state_rot.detach().to("cpu", torch.float64).clone(),
            query_time=t_k,
            ready_time=max(r_k, t_k),
            context=_check_context(reference.context),
            noise=reference.noise,
        )
        self._next_id += 1
        self._last_query_time = max(self._last_query_time, t_k)
        self._entries.append(entry)
        return entry.id

    def _select(self, t: float) -> CachedReference | None:
        ready = [e for e in self._entries if e.ready_at(t)]
        return max(ready, key=lambda e: e.id) if ready else None  # ids follow the start order

    def latest(self, t: float) -> CachedReference | None:
        """The most recently started reference with r_k <= t, or None if none is ready;
        advances the clock to t."""
        self.advance(t)
        return self._select(float(t))

    def peek(self, t: float) -> CachedReference | None:
        """What latest(t) would answer, without moving the clock (t >= the current time)."""
        return self._select(max(float(t), self._now))

    def pending(self) -> list[CachedReference]:
        """Submitted references not ready at the current time (oldest first)."""
        return [e for e in self._entries if not e.ready_at(self._now)]

    def __len__(self) -> int:
        return len(self._entries)


@dataclass(frozen=True)
class PreviousChunk:
    """The previous reference as a new query k sees it (previous_chunk_at)."""

    # (H, 10A) float32 normalized, its steps read at t_k + i / f_A, relative to S_k
    chunk: torch.Tensor
    overlap: int  # the new chunk's steps the previous one still covers
    delay_steps: int  # d = ceil(delay f_A): the new chunk's steps that execute while query k runs


def previous_chunk_at(
    previous: CachedReference,
    t_k: float,
    pos_k: torch.Tensor,
    rot_k: torch.Tensor,
    normalizer: Normalizer,
    n_arms: int,
    horizon: int,
    chunk_hz: float,
) -> PreviousChunk:
    """What a query started at t_k from S_k = (pos_k, rot_k) inherits of the previous reference: its
    chunk read at the new chunk's step times as the executor reads it (interpolate_chunk) and
    re-expressed relative to S_k, the steps it still covers, and the inference delay in steps,
    estimated as on a robot by the previous query's own (r_{k-1} - t_{k-1}). Real-time chunking
    guides towards it; training-time RTC commits its first d steps."""
    f = chunk_hz
    times = t_k + torch.arange(horizon, dtype=torch.float64) / f  # the new chunk's step times
    last = previous.query_time + (previous.chunk.shape[0] - 1) / f  # the previous chunk's last step
    overlap = int((times <= last + TIME_EPS).sum())
    # A_{k-1}(t_k + i / f)
    committed = interpolate_chunk(previous.chunk.double(), previous.query_time, times, f)
    raw = normalizer.unnormalize_actions(committed)
    moved = reexpress(
        raw,
        previous.state_pos.double(),
        previous.state_rot.double(),
        pos_k.double(),
        rot_k.double(),
        n_arms,
    )
    delay = math.ceil((previous.ready_time - previous.query_time) * f - 1e-9)
    return PreviousChunk(normalizer.normalize_actions(moved.float()), overlap, delay)
