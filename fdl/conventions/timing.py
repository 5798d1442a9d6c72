"""Time conventions (docs/architecture.md sec. 3): timestamp tolerance, causal
history grids, chunk time.

    idx, valid = hold_index(stream_time (M,), query (N,))  # latest sample <= each query time
    grid = history_grid(t (N,), history_s, rate_hz)      # (N, T) causal grid, oldest first
    stream = ChunkForceStream(history_s, horizon, image_hz, rate_hz)  # a chunk's wrench grid
    j0, w = chunk_time_index(t, t_k, f_A, horizon=H)     # fractional chunk step of t
    j0 = chunk_step(t, t_k, f_A)                         # the same j0 for one time, in plain floats
    A_k(t) = interpolate_chunk(chunk (..., H, D), t_k, times (..., K), f_A) -> (..., K, D)
    A_k(t) = interpolate_chunk_at(chunk (H, D) float64, t_k, t, f_A) -> (D,)  # the same at one time
    xi = timing_features(t, t_k, f_A)                    # (..., 2) [cache age, phase]

Chunk time. Step j = 1..H of a chunk queried at t_k is the command for t_k + (j-1)/f_A (index j-1).
`chunk_time_index` gives the fractional index of any time in that chunk and `interpolate_chunk` the
linear interpolation A_k^ref(t) in normalized coordinates, held at the last step past the chunk end.

Timing features xi_{t,k} = [cache age t - t_k (s), interpolation phase ((t - t_k) f_A) mod 1]. They
are never collinear: the age grows linearly with t while the phase is a sawtooth that wraps every
chunk step 1/f_A, so no affine map relates them (one value of the age has one phase, but the same
phase recurs at ages 1/f_A apart). On the 100 Hz grid with queries on 30 Hz frames the phase takes
the values {0, 0.1, ..., 0.9} (t - t_k is a multiple of 1/300 s), never a constant. Only in the
current_only ablation are both identically 0, which is the point of that ablation.

Chunk force stream (the implicit_rdp policy, fdl.methods.implicit_rdp.slow_fast). The wrench of a
chunk queried at t lives on the rate grid s_i = t - (T-1)/f_c + i/f_c, i = 0..L-1: the teacher's
history before t, then the chunk's own time window up to its last step (L = T + floor((H-1)
f_c / f_A)). Step j's force token reads the samples up to the latest grid point at or before
t_j = t + (j-1)/f_A (`step_ends`), never a later one. The stream is a history grid itself:
`grid(t)` = history_grid(t + lead_s, window_s), so it is built by the same causal zero-order hold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

TIME_EPS = 1e-6  # s, tolerance when comparing timestamps
TIMING_FEATURES = ("cache_age_s", "phase")


def history_grid(t: np.ndarray, history_s: float, rate_hz: float) -> np.ndarray:
    """(N,) query times -> (N, T) causal grid, oldest first, last column = t."""
    n = int(round(history_s * rate_hz)) + 1
    return t[:, None] - (n - 1 - np.arange(n))[None, :] / rate_hz


@dataclass(frozen=True)
class ChunkForceStream:
    """The wrench grid of one chunk (see the module doc): the T-sample history before t and
    the chunk's window."""

    history_s: float  # T_F
    horizon: int  # H
    image_hz: float  # f_A, the chunk step rate
    rate_hz: float  # f_c, the wrench grid's rate

    def __post_init__(self):
        if not (
            self.horizon >= 1
            and self.image_hz > 0
            and self.rate_hz > 0
            and math.isclose(self.history_s * self.rate_hz, round(self.history_s * self.rate_hz))
        ):
            raise ValueError(
                "a chunk force stream needs H >= 1, positive rates and a history of whole "
                f"samples, got H={self.horizon}, f_A={self.image_hz}, f_c={self.rate_hz}, "
                f"T_F={self.history_s}"
            )

    @property
    def history_samples(self) -> int:
        """T - 1: grid points before t (t itself is index T - 1)."""
        return int(round(self.history_s * self.rate_hz))

    @property
    def step_offsets(self) -> np.ndarray:
        """(H,) grid points from t to the latest one at or before each step time t_j."""
        return np.floor(np.arange(self.horizon) * self.rate_hz / self.image_hz + 1e-9).astype(
            np.int64
        )

    @property
    def step_ends(self) -> np.ndarray:
        """(H,) index of the last grid point step j's force token reads."""
        return self.history_samples + self.step_offsets

    @property
    def length(self) -> int:
        """L, grid points in the stream."""
        return int(self.step_ends[-1]) + 1

    @property
    def lead_s(self) -> float:
        """How far the stream's last grid point lies after the chunk's query time t."""
        return int(self.step_offsets[-1]) / self.rate_hz

    @property
    def window_s(self) -> float:
        """The stream's span as a history length: history_grid(t + lead_s, window_s, f_c)
        is the stream grid."""
        return (self.length - 1) / self.rate_hz

    def grid(self, t: np.ndarray) -> np.ndarray:
        """(N,) chunk query times -> (N, L) stream grid, oldest first."""
        return history_grid(np.asarray(t, np.float64) + self.lead_s, self.window_s, self.rate_hz)


def hold_index(stream_time: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the latest sample at or before each query time, and whether one exists."""
    idx = np.searchsorted(stream_time, query + TIME_EPS, side="right") - 1
    return np.clip(idx, 0, len(stream_time) - 1), idx >= 0


def timing_features(times, query_time, image_hz: float):
    """xi_{t,k} = [t - t_k (s), ((t - t_k) f_A) mod 1] (..., 2), numpy float64
    in -> float64, torch -> float32.

    The phase is snapped to 0 within TIME_EPS of a chunk step so it does not
    jump to ~1 on round-off.
    """
    is_torch = torch.is_tensor(times) or torch.is_tensor(query_time)
    t = torch.as_tensor(times, dtype=torch.float64)
    t_k = torch.as_tensor(query_time, dtype=torch.float64, device=t.device)
    age = t - t_k
    steps = age * image_hz
    steps = torch.where((steps - steps.round()).abs() < TIME_EPS * image_hz, steps.round(), steps)
    xi = torch.stack([age, steps - steps.floor()], dim=-1)
    return xi.float() if is_torch else xi.numpy()


def timing_features_at(t: float, t_k: float, image_hz: float) -> tuple[float, float]:
    """timing_features for one time in Python floats: the same IEEE operations in the same order, so
    bit for bit its float64 figures (tests/test_schedule.py), at a fraction of the cost of
    tensor ops on scalars."""
    age = float(t) - float(t_k)
    steps = age * image_hz
    if abs(steps - round(steps)) < TIME_EPS * image_hz:  # round: half to even, as torch.round
        steps = float(round(steps))
    return age, steps - math.floor(steps)


def chunk_time_index(t_query, t_k, image_hz: float, horizon: int | None = None):
    """Fractional position of t_query in a chunk queried at t_k: (j0, w) with
    A(t) = (1-w) A[j0] + w A[j0+1].

    Indices are 0-based (A[0] is step j=1, the command for t_k). Within TIME_EPS of a chunk step w
    is exactly 0. With `horizon` H the position is clamped at the chunk end (j0 = H-1, w = 0: the
    last step is held). t_query < t_k (beyond TIME_EPS) is an error: a query's chunk cannot serve
    earlier times. numpy in -> numpy out (int64, float64); torch in -> torch out (int64, float64)
    on the input's device.
    """
    is_torch = torch.is_tensor(t_query) or torch.is_tensor(t_k)
    t = torch.as_tensor(t_query, dtype=torch.float64)
    start = torch.as_tensor(t_k, dtype=torch.float64, device=t.device)
    s = (t - start) * image_hz
    if bool((s < -TIME_EPS * image_hz).any()):
        raise ValueError("chunk_time_index: a time lies before its chunk's query time t_k")
    s = torch.where((s - s.round()).abs() < TIME_EPS * image_hz, s.round(), s).clamp_min(0.0)
    if horizon is not None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        s = s.clamp_max(horizon - 1)
    j0 = s.floor()
    w = s - j0
    j0 = j0.long()
    return (j0, w) if is_torch else (j0.numpy(), w.numpy())


def _chunk_position(t_query: float, t_k: float, image_hz: float) -> float:
    """chunk_time_index's snapped, non-negative fractional step s for one time, in Python floats:
    the same IEEE operations in the same order, so bit for bit the tensor figure
    (tests/test_schedule.py)."""
    s = (float(t_query) - float(t_k)) * image_hz
    if s < -TIME_EPS * image_hz:
        raise ValueError("chunk_time_index: a time lies before its chunk's query time t_k")
    if abs(s - round(s)) < TIME_EPS * image_hz:
        s = float(round(s))
    return max(s, 0.0)


def chunk_step(t_query: float, t_k: float, image_hz: float) -> int:
    """chunk_time_index's j0 (unclamped) for one time, at a fraction of the cost of
    tensor ops on scalars."""
    return math.floor(_chunk_position(t_query, t_k, image_hz))


def interpolate_chunk_at(
    chunk: torch.Tensor, t_k: float, t: float, image_hz: float
) -> torch.Tensor:
    """interpolate_chunk at one time t for one float64 chunk (H, D) -> (D,), bit for bit (its
    weights computed in Python floats by the same operations); a new tensor."""
    if chunk.dtype != torch.float64 or chunk.ndim != 2:
        raise ValueError(
            f"interpolate_chunk_at takes one float64 chunk (H, D), got {chunk.dtype} "
            f"{tuple(chunk.shape)}"
        )
    s = min(_chunk_position(t, t_k, image_hz), chunk.shape[0] - 1)
    j0 = math.floor(s)
    w = s - j0
    if w == 0:
        return chunk[j0].clone()
    return (1 - w) * chunk[j0] + w * chunk[min(j0 + 1, chunk.shape[0] - 1)]


def interpolate_chunk_times(
    chunk: torch.Tensor, t_k: float, times: list[float], image_hz: float
) -> torch.Tensor:
    """interpolate_chunk at a few times for one float64 chunk (H, D) -> (N, D), bit for bit (its
    weights computed in Python floats by the same operations, the rows by the same
    tensor operations)."""
    if chunk.dtype != torch.float64 or chunk.ndim != 2:
        raise ValueError(
            f"interpolate_chunk_times takes one float64 chunk (H, D), got {chunk.dtype} "
            f"{tuple(chunk.shape)}"
        )
    last = chunk.shape[0] - 1
    s = [min(_chunk_position(t, t_k, image_hz), last) for t in times]
    j0 = [math.floor(x) for x in s]
    w = torch.tensor([x - j for x, j in zip(s, j0, strict=True)], dtype=torch.float64)[:, None]
    first, n = j0[0], len(j0)
    if (
        j0 == list(range(first, first + n)) and first + n <= last
    ):  # consecutive steps (times 1/f_A apart): slices
        a0, a1 = chunk[first : first + n], chunk[first + 1 : first + n + 1]
    else:
        a0, a1 = chunk[j0], chunk[[min(j + 1, last) for j in j0]]
    return torch.where(w == 0, a0, (1 - w) * a0 + w * a1)


def interpolate_chunk(
    chunk: torch.Tensor, t_k, times: torch.Tensor, image_hz: float
) -> torch.Tensor:
    """A_k(t) by linear interpolation between chunk steps (normalized coordinates),
    held past the chunk end.

    chunk (..., H, D) queried at t_k (...) (tensor or float), times (..., K) -> (..., K, D) in
    chunk's dtype. At exact chunk steps the result is the chunk row itself (w = 0 exactly).
    """
    h, d = chunk.shape[-2:]
    times = torch.as_tensor(times, dtype=torch.float64, device=chunk.device)
    t_k = torch.as_tensor(t_k, dtype=torch.float64, device=chunk.device)
    j0, w = chunk_time_index(times, t_k[..., None], image_hz, horizon=h)
    batch = torch.broadcast_shapes(chunk.shape[:-2], j0.shape[:-1])
    k = j0.shape[-1]
    src = chunk.expand(*batch, h, d)
    j0 = j0.expand(*batch, k)
    j1 = (j0 + 1).clamp_max(h - 1)
    a0 = src.gather(-2, j0[..., None].expand(*batch, k, d))
    a1 = src.gather(-2, j1[..., None].expand(*batch, k, d))
    w = w.expand(*batch, k)[..., None].to(chunk.dtype)
    return torch.where(w == 0, a0, (1 - w) * a0 + w * a1)
