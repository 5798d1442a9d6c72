"""Offscreen cameras at the image rate. GL contexts are created lazily, i.e. inside the process
that first renders (spawned workers), never before a fork."""

from __future__ import annotations

import hashlib
import math
import os

import mujoco
import numpy as np

MAX_GEOM = 10000  # scene capacity (mujoco.Renderer's default)
MAX_IDLE = 8  # renderers kept for reuse per process


class _Renderer:
    """What `mujoco.Renderer(model, height, width)` sets up: a GL context, MuJoCo's render context
    with the offscreen buffer selected, a scene and the default visualization options."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        buffer = model.vis.global_
        if width > buffer.offwidth or height > buffer.offheight:
            raise ValueError(
                f"images of {height}x{width} exceed the offscreen framebuffer "
                f"({buffer.offheight}x{buffer.offwidth}: visual/global offheight and offwidth)"
            )
        self.pid = os.getpid()
        self.gl = mujoco.GLContext(width, height)
        self.gl.make_current()
        # The offscreen framebuffer only as large as the images (the model's may be larger): the
        # frames do not change (they are drawn in the same viewport at the origin), each clear and
        # read touches less memory.
        size = buffer.offwidth, buffer.offheight
        buffer.offwidth, buffer.offheight = width, height
        try:
            self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        finally:
            buffer.offwidth, buffer.offheight = size
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.context)
        self.scene = mujoco.MjvScene(model=model, maxgeom=MAX_GEOM)
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.pixels = np.empty((height, width, 3), np.uint8)

    def free(self) -> None:
        if self.context is not None:
            self.gl.make_current()
            self.context.free()
            self.context = None
        self.gl.free()


# Idle renderers by (model identity, image size). MuJoCo's render context holds what it uploaded
# from the model (meshes, textures, height fields, skins, fonts); copies of one compiled model share
# them, and the episode parameters a task writes into its model (poses, sizes, masses, friction) are
# read from the model at every frame. A reused renderer therefore draws exactly what a new one
# would, and saves the context set-up and the renderer's shader compilation (tens of
# milliseconds per episode).
_IDLE: dict[tuple, list[_Renderer]] = {}


def _assets(model: mujoco.MjModel) -> str:
    """A digest of the model data a render context uploads."""
    digest = hashlib.sha1()
    for array in (
        model.mesh_vert,
        model.mesh_face,
        model.mesh_normal,
        model.mesh_texcoord,
        model.tex_data,
        model.hfield_data,
        model.skin_vert,
        model.skin_face,
    ):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


class CameraRig:
    """Renders every named camera at `rate_hz`; frame k is due on the first control
    tick at or after k/rate.

    The frames are those of `mujoco.Renderer(model, height, width)` (the same context, scene,
    options and calls), drawn by MuJoCo's own functions with one GL context switch per frame.
    `reuse_key` (the model's MJCF text) lets a rig take over the renderer a closed rig of the
    same model left behind.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        names: tuple[str, ...],
        height: int,
        width: int,
        rate_hz: float,
        control_hz: float,
        reuse_key: str | None = None,
    ):
        missing = [n for n in names if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, n) < 0]
        if missing:
            raise ValueError(
                f"cameras {missing} are not in the model; available: {camera_names(model)}"
            )
        self.model, self.names, self.height, self.width = model, names, height, width
        self.rate_hz, self.control_hz = rate_hz, control_hz
        self._reuse_key = reuse_key
        self._key = None
        self._renderer: _Renderer | None = None
        self._cameras = []
        for name in names:
            camera = mujoco.MjvCamera()
            camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            self._cameras.append(camera)
        self._next_frame = 0
        self._due_tick = 0

    def reset(self) -> None:
        self._next_frame = 0
        self._due_tick = 0

    def due(self, tick: int) -> bool:
        """Whether a frame is due at control tick `tick` (integer arithmetic, no float drift)."""
        return tick >= self._due_tick

    def _open(self) -> _Renderer:
        if self._reuse_key is not None:
            self._key = (self._reuse_key, _assets(self.model), self.height, self.width)
            idle = _IDLE.get(self._key)
            while idle:
                renderer = idle.pop()
                if renderer.pid == os.getpid():  # never a context inherited through a fork
                    return renderer
        return _Renderer(self.model, self.height, self.width)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{camera: (H, W, 3) uint8} for the current state; advances the frame counter."""
        if self._renderer is None:
            self._renderer = self._open()
        renderer = self._renderer
        renderer.gl.make_current()
        model, scene, context, rect, pixels = (
            self.model,
            renderer.scene,
            renderer.context,
            renderer.rect,
            renderer.pixels,
        )
        frames = {}
        for name, camera in zip(self.names, self._cameras, strict=True):
            mujoco.mjv_updateScene(
                model, data, renderer.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL.value, scene
            )
            mujoco.mjr_render(rect, scene, context)
            mujoco.mjr_readPixels(pixels, None, rect, context)
            frames[name] = pixels[::-1].copy()  # OpenGL's rows run bottom-up
        self._next_frame += 1
        self._due_tick = math.ceil(self._next_frame * self.control_hz / self.rate_hz - 1e-9)
        return frames

    def close(self) -> None:
        renderer, self._renderer = self._renderer, None
        if renderer is None:
            return
        if self._key is not None and sum(len(v) for v in _IDLE.values()) < MAX_IDLE:
            _IDLE.setdefault(self._key, []).append(renderer)
        else:
            renderer.free()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001, S110 - at interpreter exit the EGL display may already be gone
            pass


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
