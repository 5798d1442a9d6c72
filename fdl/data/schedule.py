"""Asynchronous schedule replay (docs/architecture.md sec. 5, paper Sec. III-D): the cached
reference each correction sees.

    cfg = ScheduleConfig(period_min_s=0.15, period_max_s=0.40, latency_mean_s=0.19,
        latency_extra_max_s=0.0, ...)
    sched = sample_schedule(frame_times (N,), episode_end_s, cfg, seed, image_hz=30.0) -> Schedule
    sched.query_time (Q,) t_k   sched.ready_time (Q,) r_k   sched.query_frame (Q,)
                                sched.noise_seed (Q,)
    sched.correction_time (M,) t   sched.selected_query (M,) k(t)   sched.timing_features() (M, 2)
    sched.noise(k, shape) -> eps_k (regenerated from the schedule seed and k)
    np.savez(path, **sched.to_dict());  Schedule.from_dict(np.load(path))
        # replayed identically every epoch

Timeline of one episode. Reference query k starts at an image frame time t_k (the first at the first
frame), takes latency_k ~ clip(N(latency_mean, latency_jitter), latency_min) and is ready at
r_k = t_k + latency_k. With period_k ~ U(period_min, period_max) the next query starts at the first
frame at or after max(t_k + period_k, r_k) (serial inference: one reference query in flight at a
time, like the paper's ~5 Hz teacher) or t_k + period_k (serial=False: queries may overlap). Queries
are drawn until no frame is left before the episode end. Correction times are the control ticks
i / correction_hz (the absolute 100 Hz grid of the proprio/wrench streams, so S_t and F_t are
samples, not interpolations) from the first ready time to the episode end, both inclusive. Each
correction time t uses k(t) = the most recently STARTED query with r_k <= t (TIME_EPS tolerance); a
later query that has started but is not ready yet is never used. Correction times before the first
ready time are dropped (there is no reference to correct).

More: docs/training.md, "The schedule of stage 3".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch

from fdl.config.schema import ScheduleConfig
from fdl.conventions.timing import TIME_EPS, timing_features

# Schedule keys added after targets were first cached, with the value that reproduces the schedule
# without them: a config at these values keys the same target cache as before they existed
# (fdl.targets.extract.cache_key).
NEUTRAL_KEYS = {"latency_extra_max_s": 0.0}


def schedule_spec(config: Mapping) -> dict:
    """The schedule section as it keys cached targets: NEUTRAL_KEYS at their
    neutral value left out."""
    return {
        k: v for k, v in dict(config).items() if not (k in NEUTRAL_KEYS and v == NEUTRAL_KEYS[k])
    }


# --- timing helpers (numpy or torch) --------------------------------------------------------------


def select_query(query_time, ready_time, times) -> np.ndarray:
    """For each time t the index of the most recently started query with r_k <= t, or
    -1 if none is ready.

    query_time (Q,) start times (non-decreasing), ready_time (Q,) = start + latency, times
    (M,) -> (M,) int64. A query that started but is not ready at t is skipped in favour of the
    newest older one that is.
    """
    start, ready = np.asarray(query_time, np.float64), np.asarray(ready_time, np.float64)
    t = np.atleast_1d(np.asarray(times, np.float64))
    if start.shape != ready.shape or start.ndim != 1:
        raise ValueError(
            f"query_time and ready_time must be (Q,) alike, got {start.shape} and {ready.shape}"
        )
    if np.any(np.diff(start) < 0) or np.any(ready < start - TIME_EPS):
        raise ValueError(
            "query start times must be non-decreasing and no query may be ready before it starts"
        )
    if start.size == 0:
        return np.full(t.shape, -1, np.int64)
    order = np.argsort(ready, kind="stable")  # queries in the order they become ready
    newest = np.maximum.accumulate(order)  # newest started query among the first i+1 ready ones
    n_ready = np.searchsorted(ready[order], t + TIME_EPS, side="right")
    return np.where(n_ready > 0, newest[np.maximum(n_ready - 1, 0)], -1).astype(np.int64)


# --- the schedule ---------------------------------------------------------------------------------


def query_noise_seed(seed: int | Sequence[int], k: int) -> int:
    """Deterministic 63-bit torch seed of reference query k of a schedule with `seed`."""
    entropy = [int(s) for s in np.atleast_1d(seed)]
    state = np.random.SeedSequence(entropy, spawn_key=(1, int(k))).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))  # < 2**63, a valid int64 and torch seed


@dataclass(eq=False)
class Schedule:
    """One episode's sampled timeline. Q reference queries, M correction times.
    Plain numpy arrays."""

    seed: np.ndarray  # (S,) int64 entropy of the schedule's SeedSequence
    image_hz: float  # f_A, the chunk step rate used by the timing features
    # (Q,) float64 t_k, on image frame times (current_only: = correction time)
    query_time: np.ndarray
    ready_time: np.ndarray  # (Q,) float64 r_k = t_k + latency_k
    period: np.ndarray  # (Q,) float64 sampled period_k (current_only: 1 / correction_hz)
    # (Q,) int64 index of the image frame of query k (its prefix E_k, state S_k)
    query_frame: np.ndarray
    noise_seed: np.ndarray  # (Q,) int64 torch seed of eps_k
    correction_time: np.ndarray  # (M,) float64 t on the correction grid
    selected_query: np.ndarray  # (M,) int64 k(t)
    config: ScheduleConfig

    def __post_init__(self):
        q, m = self.query_time.shape[0], self.correction_time.shape[0]
        for name, n in (
            ("ready_time", q),
            ("period", q),
            ("query_frame", q),
            ("noise_seed", q),
            ("selected_query", m),
        ):
            if getattr(self, name).shape != (n,):
                raise ValueError(
                    f"Schedule.{name} must have shape ({n},), got {getattr(self, name).shape}"
                )
        if m and (self.selected_query.min() < 0 or self.selected_query.max() >= q):
            raise ValueError("Schedule.selected_query holds an index outside the queries")

    def __len__(self) -> int:
        return int(self.correction_time.shape[0])

    @property
    def n_queries(self) -> int:
        return int(self.query_time.shape[0])

    @property
    def latency(self) -> np.ndarray:
        return self.ready_time - self.query_time

    def selected(self, t) -> np.ndarray:
        """Query index for arbitrary times (M,) (-1 where no query is ready yet)."""
        return select_query(self.query_time, self.ready_time, t)

    def cache_age(self) -> np.ndarray:
        """(M,) t - t_k of every correction time."""
        return self.correction_time - self.query_time[self.selected_query]

    def timing_features(self) -> np.ndarray:
        """(M, 2) float64 [cache age (s), interpolation phase in [0, 1)] (TIMING_FEATURES)."""
        return timing_features(
            self.correction_time, self.query_time[self.selected_query], self.image_hz
        )

    def step_times(self, k_steps: int) -> np.ndarray:
        """(M, K) t_j = t + (j-1)/f_A, the times of the K correction steps."""
        return self.correction_time[:, None] + np.arange(k_steps)[None, :] / self.image_hz

    def noise(
        self, k: int, shape: Sequence[int], dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """eps_k ~ N(0, I) of the given shape, regenerated identically from query k's seed."""
        g = torch.Generator().manual_seed(int(self.noise_seed[k]))
        return torch.randn(tuple(shape), generator=g, dtype=dtype)

    def to_dict(self) -> dict[str, np.ndarray]:
        """Plain arrays (np.savez / torch.save(weights_only) friendly); config fields
        as 'config_<name>'."""
        out = {
            f.name: np.asarray(getattr(self, f.name)) for f in fields(self) if f.name != "config"
        }
        out["image_hz"] = np.asarray(self.image_hz, np.float64)
        out.update({f"config_{k}": np.asarray(v) for k, v in asdict(self.config).items()})
        return out

    @classmethod
    def from_dict(cls, data: Mapping) -> Schedule:
        """The inverse of to_dict; config fields a saved schedule predates (NEUTRAL_KEYS)
        take their defaults."""
        names = [f.name for f in fields(ScheduleConfig)]
        missing = [
            k
            for k in [f.name for f in fields(cls) if f.name != "config"]
            + [f"config_{n}" for n in names]
            if k not in data and k.removeprefix("config_") not in NEUTRAL_KEYS
        ]
        if missing:
            raise KeyError(f"not a saved Schedule: missing keys {missing}")
        config = ScheduleConfig.from_mapping(
            {n: np.asarray(data[f"config_{n}"]).item() for n in names if f"config_{n}" in data}
        )
        arrays = {
            "seed": np.asarray(data["seed"], np.int64),
            "image_hz": float(np.asarray(data["image_hz"])),
            "query_time": np.asarray(data["query_time"], np.float64),
            "ready_time": np.asarray(data["ready_time"], np.float64),
            "period": np.asarray(data["period"], np.float64),
            "query_frame": np.asarray(data["query_frame"], np.int64),
            "noise_seed": np.asarray(data["noise_seed"], np.int64),
            "correction_time": np.asarray(data["correction_time"], np.float64),
            "selected_query": np.asarray(data["selected_query"], np.int64),
        }
        return cls(config=config, **arrays)


def _correction_grid(start_s: float, end_s: float, hz: float) -> np.ndarray:
    first = math.ceil(start_s * hz - TIME_EPS * hz)
    last = math.floor(end_s * hz + TIME_EPS * hz)
    return np.arange(first, last + 1, dtype=np.float64) / hz


def sample_schedule(
    frame_times,
    episode_end_s: float,
    config: ScheduleConfig,
    seed: int | Sequence[int],
    image_hz: float = 30.0,
) -> Schedule:
    """Sample one episode's schedule (see the module docstring). Deterministic in
    (frame_times, end, config, seed).

    frame_times (N,) image frame times (s, increasing), episode_end_s the last time corrections may
    be made (e.g. the last control sample), image_hz = f_A (data.image_hz) for the timing features.
    An episode too short for its first query to become ready yields a schedule with M = 0.
    """
    frames = np.asarray(frame_times, np.float64)
    if frames.ndim != 1 or frames.size == 0:
        raise ValueError(f"frame_times must be a non-empty (N,) array, got shape {frames.shape}")
    if not np.all(np.isfinite(frames)) or np.any(np.diff(frames) <= 0):
        raise ValueError("frame_times must be finite and strictly increasing")
    if not (math.isfinite(episode_end_s) and episode_end_s >= frames[0]):
        raise ValueError(
            f"episode_end_s={episode_end_s} must be finite and >= the first frame time {frames[0]}"
        )
    if not (image_hz > 0):
        raise ValueError(f"image_hz must be > 0, got {image_hz}")
    entropy = np.array([int(s) for s in np.atleast_1d(seed)], np.int64)
    if (entropy < 0).any():
        raise ValueError(f"schedule seeds must be non-negative integers, got {seed}")

    if config.current_only:
        times = _correction_grid(frames[0], episode_end_s, config.correction_hz)
        frame = np.searchsorted(frames, times + TIME_EPS, side="right") - 1
        query_time, ready_time, query_frame = times, times.copy(), frame.astype(np.int64)
        period = np.full(times.shape, 1.0 / config.correction_hz)
    else:
        rng = np.random.default_rng(np.random.SeedSequence(entropy.tolist(), spawn_key=(0,)))
        starts, readies, periods, idx = [], [], [], 0
        while True:
            t_k = frames[idx]
            period = rng.uniform(config.period_min_s, config.period_max_s)
            latency = max(
                config.latency_min_s, rng.normal(config.latency_mean_s, config.latency_jitter_s)
            )
            if (
                config.latency_extra_max_s > 0
            ):  # no draw at 0: the default schedule stays bit-identical
                latency += rng.uniform(0.0, config.latency_extra_max_s)
            starts.append(idx)
            readies.append(t_k + latency)
            periods.append(period)
            earliest = t_k + period
            if config.serial:
                earliest = max(earliest, t_k + latency)
            # first frame at or after it
            idx = int(np.searchsorted(frames, earliest - TIME_EPS, side="left"))
            if idx >= frames.size or frames[idx] > episode_end_s + TIME_EPS:
                break
        query_frame = np.asarray(starts, np.int64)
        query_time, ready_time = frames[query_frame], np.asarray(readies, np.float64)
        period = np.asarray(periods, np.float64)
        times = _correction_grid(ready_time.min(), episode_end_s, config.correction_hz)

    selected = select_query(query_time, ready_time, times)
    keep = selected >= 0
    noise = np.array([query_noise_seed(entropy, k) for k in range(query_time.size)], np.int64)
    return Schedule(
        seed=entropy,
        image_hz=float(image_hz),
        query_time=query_time,
        ready_time=ready_time,
        period=period,
        query_frame=query_frame,
        noise_seed=noise,
        correction_time=times[keep],
        selected_query=selected[keep],
        config=config,
    )
