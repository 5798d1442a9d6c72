"""The per-tick trace of an episode (fdl.deploy.loop.run_episode(trace=True)), N ticks, A arms.

    trace = Trace(executor)
    trace.add(t, obs, true_wrench, command_pos, cmd, cache_age_s, filtered_force_n)  # once per tick
    trace.arrays() -> {name: array}

Arrays: time (N,), wrench / true_wrench (N, A, 6) estimated and true contact wrench,
tcp_pos / command_pos (N, A, 3), source (N,) index into SOURCES, reference_id / query_id / step (N,)
(-1 where none), cache_age_s (N,) t - t_k of the reference in use (NaN while holding),
filtered_force_n (N, A) the filtered estimated contact force norm, and the translational correction
of student commands (N, A) in m: correction_m (the clipped total, command minus the reference alone
at t_j), force_correction_m / delay_correction_m (the clipped dF_hat / dD_hat parts); NaN elsewhere.
The corrections are the parts the executor composed the command from (Command.composition).
"""

from __future__ import annotations

import numpy as np

from fdl.deploy.executor import Command, Executor

SOURCES = (
    "hold",
    "reference",
    "student",
    "held",
)  # trace codes 0-3: what commanded a tick (held: stale rule hold)
FIELDS = (
    "time",
    "wrench",
    "true_wrench",
    "tcp_pos",
    "command_pos",
    "source",
    "reference_id",
    "query_id",
    "step",
    "cache_age_s",
    "filtered_force_n",
    "correction_m",
    "force_correction_m",
    "delay_correction_m",
)


def source_code(cmd: Command | None) -> int:
    """The SOURCES index of what commanded a tick (None: the robot held its pose)."""
    return 0 if cmd is None else SOURCES.index(cmd.source)


class Trace:
    """Collects the per-tick rows of one episode (see the module doc)."""

    def __init__(self, executor: Executor):
        self.executor = executor
        self.rows: dict[str, list] = {k: [] for k in FIELDS}

    def _corrections(self, cmd: Command | None) -> list[np.ndarray]:
        """Translational correction per arm (m): total, force part, delay part (NaN
        where there is none)."""
        nan = np.full(self.executor.n_arms, np.nan)
        parts = None if cmd is None else cmd.composition
        if parts is None:
            return [nan, nan, nan]
        magnitude = self.executor.clip.magnitude
        return [
            nan if x is None else magnitude(x, parts.reference)[0].numpy() / 1000.0
            for x in (parts.total, parts.force, parts.delay)
        ]

    def add(
        self,
        t: float,
        obs: dict,
        true_wrench: np.ndarray,
        command_pos: np.ndarray,
        cmd: Command | None,
        cache_age_s: float,
        filtered_force_n: np.ndarray,
    ) -> None:
        total, force, delay = self._corrections(cmd)
        row = dict(
            time=t,
            wrench=np.asarray(obs["wrench"], float).copy(),
            true_wrench=true_wrench,
            tcp_pos=np.asarray(obs["tcp_pos"], float).copy(),
            command_pos=command_pos.copy(),
            source=source_code(cmd),
            reference_id=-1 if cmd is None else cmd.reference_id,
            query_id=-1 if cmd is None or cmd.query_id is None else cmd.query_id,
            step=-1 if cmd is None or cmd.step is None else cmd.step,
            cache_age_s=cache_age_s,
            filtered_force_n=filtered_force_n,
            correction_m=total,
            force_correction_m=force,
            delay_correction_m=delay,
        )
        for k, v in row.items():
            self.rows[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v) for k, v in self.rows.items()}
        out["time"] = out["time"].astype(np.float64)
        return out
