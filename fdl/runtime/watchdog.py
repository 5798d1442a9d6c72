"""The runtime's watchdog: a thread of its own that stops the robot when the control loop
or the teacher fails.

    watchdog = Watchdog(robot, teacher, first_deadline, period, missed_ticks, teacher_timeout_s)
    watchdog.start()
    watchdog.beat(deadline)      # the control loop: a command reached the robot by this deadline
    watchdog.tripped     # None, or (cause, why) it stopped the robot: cause "deadlines" | "teacher"
    watchdog.close()

It trips, calls robot.stop() once and ends, when
  - `missed_ticks` control deadlines in a row have passed without a command on time: the clock is
    past the last deadline met + missed_ticks periods. Because it reads the clock in its own thread,
    a loop that hangs inside a tick (and so never reports its misses) stops the robot all the same;
  - the teacher server's process has exited (a server of the run's own), or a teacher query has gone
    unanswered for teacher_timeout_s (any server, a remote one included).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class Watchdog:
    """See the module doc. `check(now)` is the decision, `start()` runs it every half
    period in a thread."""

    def __init__(
        self,
        robot,
        teacher,
        first_deadline: float,
        period: float,
        missed_ticks: int,
        teacher_timeout_s: float,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self.robot, self.teacher, self.period, self.clock = robot, teacher, float(period), clock
        self.missed_ticks, self.teacher_timeout_s = int(missed_ticks), float(teacher_timeout_s)
        # as if the tick before the first had met its deadline
        self.last_met = float(first_deadline) - self.period
        self.tripped: tuple[str, str] | None = None
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="fdl-watchdog", daemon=True)

    def beat(self, deadline: float) -> None:
        self.last_met = max(self.last_met, deadline)

    def check(self, now: float) -> tuple[str, str] | None:
        """(cause, why) the robot must stop at `now`, or None."""
        if now > self.last_met + self.missed_ticks * self.period:
            return (
                "deadlines",
                f"{self.missed_ticks} control deadlines missed in a row "
                "(realtime.watchdog_missed_ticks)",
            )
        if self.teacher.exited():
            return "teacher", "the teacher server process exited"
        since = self.teacher.pending_since
        if since is not None and now - since > self.teacher_timeout_s:
            return (
                "teacher",
                f"a teacher query was not answered within {self.teacher_timeout_s:g} s "
                "(realtime.teacher_timeout_s)",
            )
        return None

    def _watch(self) -> None:
        while not self._closing.wait(self.period / 2):
            reason = self.check(self.clock())
            if reason is not None:
                self.tripped = reason
                self.robot.stop()
                return

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        if self._thread.is_alive():
            self._thread.join()
