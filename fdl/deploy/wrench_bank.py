"""The wrench source of the shuffled-force control (execution ablation shuffled_correction_input).

    bank = WrenchBank.from_dataset(dataset_dir, history_s=0.1, rate_hz=100.0)
        # the task's demonstrations
    replay = bank.replay(seed)               # the donor of the trial with this seed (deterministic)
    values (T, 6A) float32, mask (T,) bool = replay.history(t)    # N and N*m, every step valid

The bank holds the estimated wrench stream (the simulator's joint-torque estimate, sensor noise
included) of every episode of the task's demonstration dataset: real readings of the same sensor on
the same task, so the same marginal statistics, from episodes whose seeds are disjoint from every
evaluation seed, so the wrong context. A trial draws ONE donor episode and a start offset tau_0 from
SeedSequence([trial seed], spawn_key=(SHUFFLE_STREAM,)), and the student's history at episode time t
is the donor's causal history (fdl.data.windows.wrench_histories) at donor time

    s(t) = t_0 + T_F + (tau_0 + t) mod (D - t_0 - T_F)
        (t_0, D: the donor's first and last sample time)

a temporally coherent real signal that wraps to the donor's start past its end and is never padded.
It depends on the trial seed and the dataset only: not on the worker count or on what ran before.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fdl.data.windows import wrench_histories
from sim.dataset import Dataset

SHUFFLE_STREAM = 11  # SeedSequence spawn key of the per-trial donor draw


@dataclass(frozen=True)
class WrenchReplay:
    """One trial's donor: a recorded estimated-wrench stream replayed from offset tau_0."""

    donor_seed: int  # collection seed of the donor episode
    offset_s: float  # tau_0
    stream: dict  # {"wrench/time": (M,), "wrench/estimated": (M, A, 6)}
    history_s: float
    rate_hz: float

    def donor_time(self, t: float) -> float:
        """s(t): where the donor's stream is read at episode time t."""
        times = self.stream["wrench/time"]
        start = float(times[0]) + self.history_s
        return start + (self.offset_s + float(t)) % (float(times[-1]) - start)

    def history(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(T, 6A) float32 donor history at s(t) (N and N*m) and its mask (T,) bool (all True)."""
        values, mask = wrench_histories(
            self.stream, np.array([self.donor_time(t)]), self.history_s, self.rate_hz
        )
        return values[0], mask[0]


class WrenchBank:
    """Estimated-wrench streams of recorded episodes, the donors of the shuffled-force control."""

    def __init__(self, streams: dict[int, dict], history_s: float, rate_hz: float):
        self.history_s, self.rate_hz = float(history_s), float(rate_hz)
        min_len = self.history_s + 1.0 / self.rate_hz
        self.streams = {
            s: v
            for s, v in sorted(streams.items())
            if float(v["wrench/time"][-1]) - float(v["wrench/time"][0]) > min_len
        }
        if not self.streams:
            raise ValueError(
                f"no recorded episode is longer than the {self.history_s} s wrench history"
            )

    @classmethod
    def from_dataset(cls, path: str | Path, history_s: float, rate_hz: float) -> WrenchBank:
        """Every episode of a sim.dataset directory (the wrench streams only)."""
        dataset = Dataset(path)
        streams = {}
        for i in range(len(dataset)):
            episode = dataset.load(i, images=False)
            streams[int(episode.seed)] = {
                k: np.asarray(episode[k]) for k in ("wrench/time", "wrench/estimated")
            }
        return cls(streams, history_s, rate_hz)

    def replay(self, seed: int) -> WrenchReplay:
        """The donor of the trial with this seed: an episode and an offset drawn
        from the seed alone."""
        rng = np.random.default_rng(
            np.random.SeedSequence([int(seed)], spawn_key=(SHUFFLE_STREAM,))
        )
        seeds = list(self.streams)
        donor = seeds[int(rng.integers(len(seeds)))]
        stream = self.streams[donor]
        times = stream["wrench/time"]
        offset = float(rng.uniform(0.0, float(times[-1]) - float(times[0]) - self.history_s))
        return WrenchReplay(donor, offset, stream, self.history_s, self.rate_hz)
