"""Camera frames drawn only when read: an evaluation renders the frames its teacher
queries (and videos) use.

    env = on_demand_frames(make_env(task, cameras=True, config=...))
        # the same env, frames deferred

A sim Env renders every camera on every frame tick (30 Hz), but a teacher query reads one frame in
six (the 0.19 s latency puts the next query six frames later) and nothing else reads them.
on_demand_frames puts a stand-in for the env's camera rig (sim.cameras.CameraRig): frames fall due
on the rig's own schedule (obs["images"] is present on exactly the same ticks, with the same camera
names), but each is drawn by the rig when the observation's images are first read, from the
simulator state of that tick, so it is the frame the env would have drawn. Reading it after the env
has stepped on is an error. Rendering changes nothing in the simulation, so outcomes and traces are
those of the eager env (tests/test_agent.py).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import numpy as np


class DeferredFrames(Mapping):
    """{camera: (H, W, 3) uint8} of one frame tick, rendered on first access."""

    def __init__(self, rig, data, env, tick: int):
        self._rig, self._data, self._env, self._tick = rig, data, env, tick
        self._frames: dict[str, np.ndarray] | None = None

    def _render(self) -> dict[str, np.ndarray]:
        if self._frames is None:
            if self._env.tick != self._tick:
                raise RuntimeError(
                    f"the frame of tick {self._tick} was first read at tick {self._env.tick}: a "
                    "deferred frame must be read before the env steps"
                )
            self._frames = self._rig.render(self._data)
        return self._frames

    def __getitem__(self, name: str) -> np.ndarray:
        return self._render()[name]

    def __contains__(self, name) -> bool:  # without rendering
        return name in self._rig.names

    def __iter__(self) -> Iterator[str]:
        return iter(self._rig.names)

    def __len__(self) -> int:
        return len(self._rig.names)


class _DeferredRig:
    """Stands in for an Env's CameraRig (due / render / reset / close): the rig's
    schedule, deferred frames."""

    def __init__(self, rig, env):
        self.rig, self.env, self.names = rig, env, rig.names
        self._next_frame = 0

    def reset(self) -> None:
        self._next_frame = 0
        self.rig.reset()

    def due(self, tick: int) -> bool:
        """Frame k is due on the first control tick at or after k / rate
        (sim.cameras.CameraRig.due)."""
        return tick >= math.ceil(self._next_frame * self.rig.control_hz / self.rig.rate_hz - 1e-9)

    def render(self, data) -> DeferredFrames:
        self._next_frame += 1
        return DeferredFrames(self.rig, data, self.env, self.env.tick)

    def close(self) -> None:
        self.rig.close()


def on_demand_frames(env):
    """`env` with its camera frames drawn only when read (see the module doc); an env without
    cameras unchanged."""
    rig = getattr(env, "cameras", None)
    if rig is not None and not isinstance(rig, _DeferredRig):
        env.cameras = _DeferredRig(rig, env)
    return env
