"""Offscreen cameras at the image rate. Renderers are created lazily, i.e. inside the process
that first renders (spawned workers), never before a fork."""

from __future__ import annotations

import math

import mujoco
import numpy as np


class CameraRig:
    """Renders every named camera at `rate_hz`; frame k is due on the first control tick at or after k/rate."""

    def __init__(self, model: mujoco.MjModel, names: tuple[str, ...], height: int, width: int,
                 rate_hz: float, control_hz: float):
        missing = [n for n in names if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, n) < 0]
        if missing:
            raise ValueError(f"cameras {missing} are not in the model; available: {camera_names(model)}")
        self.model, self.names, self.height, self.width = model, names, height, width
        self.rate_hz, self.control_hz = rate_hz, control_hz
        self._renderer: mujoco.Renderer | None = None
        self._next_frame = 0

    def reset(self) -> None:
        self._next_frame = 0

    def due(self, tick: int) -> bool:
        """Whether a frame is due at control tick `tick` (integer arithmetic, no float drift)."""
        return tick >= math.ceil(self._next_frame * self.control_hz / self.rate_hz - 1e-9)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{camera: (H, W, 3) uint8} for the current state; advances the frame counter."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
        frames = {}
        for name in self.names:
            self._renderer.update_scene(data, camera=name)
            frames[name] = self._renderer.render().copy()
        self._next_frame += 1
        return frames

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
