"""Offscreen cameras at the image rate. The GL context is created lazily, i.e. inside the process
that first renders (spawned workers), never before a fork."""

from __future__ import annotations

import math

import mujoco
import numpy as np

MAX_GEOM = 10000  # scene capacity (mujoco.Renderer's default)


class CameraRig:
    """Renders every named camera at `rate_hz`; frame k is due on the first control tick at or after k/rate.

    The frames are what `mujoco.Renderer(model, height, width)` renders (the same context, scene, options and
    calls), drawn by MuJoCo's own functions: one GL context switch per frame, no per-image Python set-up.
    """

    def __init__(self, model: mujoco.MjModel, names: tuple[str, ...], height: int, width: int,
                 rate_hz: float, control_hz: float):
        missing = [n for n in names if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, n) < 0]
        if missing:
            raise ValueError(f"cameras {missing} are not in the model; available: {camera_names(model)}")
        self.model, self.names, self.height, self.width = model, names, height, width
        self.rate_hz, self.control_hz = rate_hz, control_hz
        self._gl = self._context = None
        self._next_frame = 0
        self._due_tick = 0

    def reset(self) -> None:
        self._next_frame = 0
        self._due_tick = 0

    def due(self, tick: int) -> bool:
        """Whether a frame is due at control tick `tick` (integer arithmetic, no float drift)."""
        return tick >= self._due_tick

    def _due_tick_of(self, frame: int) -> int:
        return math.ceil(frame * self.control_hz / self.rate_hz - 1e-9)

    def _open(self) -> None:
        model = self.model
        buffer = model.vis.global_
        if self.width > buffer.offwidth or self.height > buffer.offheight:
            raise ValueError(f"images of {self.height}x{self.width} exceed the offscreen framebuffer "
                             f"({buffer.offheight}x{buffer.offwidth}: visual/global offheight and offwidth)")
        self._gl = mujoco.GLContext(self.width, self.height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._scene = mujoco.MjvScene(model=model, maxgeom=MAX_GEOM)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._cameras = []
        for name in self.names:
            camera = mujoco.MjvCamera()
            camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            self._cameras.append(camera)
        self._pixels = np.empty((self.height, self.width, 3), np.uint8)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{camera: (H, W, 3) uint8} for the current state; advances the frame counter."""
        if self._context is None:
            self._open()
        self._gl.make_current()
        model, scene, context, rect, pixels = self.model, self._scene, self._context, self._rect, self._pixels
        frames = {}
        for name, camera in zip(self.names, self._cameras, strict=True):
            mujoco.mjv_updateScene(model, data, self._option, None, camera, mujoco.mjtCatBit.mjCAT_ALL.value, scene)
            mujoco.mjr_render(rect, scene, context)
            mujoco.mjr_readPixels(pixels, None, rect, context)
            frames[name] = pixels[::-1].copy()  # OpenGL's rows run bottom-up
        self._next_frame += 1
        self._due_tick = self._due_tick_of(self._next_frame)
        return frames

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        self.close()


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
