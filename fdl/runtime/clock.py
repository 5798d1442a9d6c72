"""Ticks on absolute deadlines of a monotonic clock: tick k is due at start + k * period,
whatever came before.

    ticks = TickClock(start, period)          # time.perf_counter and time.sleep unless given others
    tick = ticks.next()       # waits until the next tick is due: Tick(index, due, started, skipped)
    sleep_until(t)                              # the same wait for one absolute time

A tick's due time is computed from its index, never from the previous tick's end, so an overshooting
sleep or a long tick shifts no later tick (no drift). A tick that comes due while an earlier one
still runs is late and runs at once; ticks whose whole period has passed are skipped (counted in
`skipped`), never run in a burst to catch up: the next tick run is the latest one due.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass


def sleep_until(
    t: float,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> None:
    """Return once clock() >= t."""
    while (remaining := t - clock()) > 0:
        sleep(remaining)


@dataclass(frozen=True)
class Tick:
    index: int
    due: float  # start + index * period
    started: float  # clock() when the wait ended (>= due)
    skipped: int  # ticks before this one that were never run (their period had passed)


class TickClock:
    """See the module doc."""

    def __init__(
        self,
        start: float,
        period: float,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"the tick period must be finite and > 0, got {period}")
        self.start, self.period, self.clock, self.sleep = float(start), float(period), clock, sleep
        self._next = 0

    def next(self) -> Tick:
        k = self._next
        # the latest tick already due
        latest = math.floor((self.clock() - self.start) / self.period)
        skipped = max(0, latest - k)
        k += skipped
        due = self.start + k * self.period
        sleep_until(due, self.clock, self.sleep)
        self._next = k + 1
        return Tick(k, due, self.clock(), skipped)
