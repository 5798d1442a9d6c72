"""Bimanual whiteboard wiping: arm a0_ holds a hand-held whiteboard by its handle, arm a1_
wipes a strip on it.

The board is a plate at the end of a handle in a0_'s grip, REACH along world +y from the holder's
TCP; nothing but a0_'s impedance holds it, so the wiper's press sinks and tips it unless the holder
pushes back. Hidden, only contact reveals it: how the board sits in the grip, its height
(+-HEIGHT_OFFSET) and tilt (+-TILT about both horizontal axes), so an eraser moved to the seen
surface floats above the board or digs into it. The strip runs along world x through the board
centre, split into N_CELLS cells; a cell is wiped when the eraser centre passes over it while the
true normal force lies in FORCE_BAND. Success: at least SUCCESS_FRACTION of the cells wiped and the
contact force never at DAMAGE_N.

Variant `unseen`: a different board: round, smaller (radius 7.5 cm, an 11 cm strip) and foam-backed
(a softer surface than the felt, SOFT_BOARD, so the same press sinks deeper).

Damage: DAMAGE_N on either hand: whiteboard_wiping's limit (a board's mount or the eraser holder
gives way at about 30 N; here the board's handle). Time limit 15 s.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN, rot_x, rot_y, rot_z
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import EpisodeParams, StartPose
from sim.tasks.bimanual.base import ARMS, BimanualTask
from sim.tasks.whiteboard_wiping import (
    DAMAGE_N,
    ERASER_HALF,
    ERASER_REACH,
    FELT,
    FORCE_BAND,
    SUCCESS_FRACTION,
)

REACH = 0.20  # board centre from the holder's TCP along world +y, m
BOARD_TOP = 0.005  # nominal board surface above the holder's TCP, m
BOARD_THICKNESS = 0.01
# variant -> (shape, half size along world x (strip), half size along world y), strip half length
BOARDS = {
    "default": (("box", 0.12, 0.07), 0.09),
    "unseen": (("cylinder", 0.075, 0.075), 0.055),
}
# unseen: a foam-backed surface softer than the felt; its priority makes its contact parameters
# win over the felt's.
SOFT_BOARD = 'priority="2" solref="0.08 1" solimp="0.1 0.95 0.01"'
N_CELLS = 10
CELL_TOLERANCE = 0.02
HEIGHT_OFFSET = 0.01
TILT = np.deg2rad(4.0)
HOLD_Z = (0.16, 0.20)  # the holder's TCP height range at the start, m
HAND_ROT = rot_z(np.pi / 2) @ DOWN


@register
class BimanualWhiteboardWiping(BimanualTask):
    name = "bimanual_whiteboard_wiping"
    instruction = "hold the whiteboard and wipe it"
    time_limit = 15.0
    damage_limit_n = DAMAGE_N
    variants = ("default", "unseen")
    working_tools = ("board", "eraser", "eraser_handle")

    @property
    def path_half(self) -> float:
        return BOARDS[self.variant][1]

    def fragment(self) -> TaskFragment:
        holder, wiper = ARMS
        (shape, half_x, half_y), _ = BOARDS[self.variant]
        t = BOARD_THICKNESS
        # Holder hand frame: x = world y, y = world x, z down. Board frame: the grip's,
        # tilted; surface at z = 0.
        size = f"{half_y} {half_x} {t / 2}" if shape == "box" else f"{half_x} {t / 2}"
        surface = SOFT_BOARD if self.variant == "unseen" else ""
        board = (
            f'<body name="board" pos="{REACH} 0 {panda.TCP_OFFSET - BOARD_TOP}"><inertial pos="0 '
            f'0 {t / 2}" mass="0.3" diaginertia="1e-3 1e-3 2e-3"/><geom name="board" '
            f'type="{shape}" pos="0 0 {t / 2}" size="{size}" friction="0.3 0.005 0.0001" '
            f'{surface} rgba="0.96 0.96 0.98 1" {holder.tool_bits}/><geom type="box" '
            f'pos="{(-REACH + 0.015 - half_y) / 2} 0 {t / 2}" '
            f'size="{(REACH - 0.015 - half_y) / 2} 0.008 {t / 2}" rgba="0.3 0.3 0.35 1" '
            'contype="0" conaffinity="0"/></body>'
        )
        top = ERASER_REACH - 2 * ERASER_HALF[2]
        # wiping along world x = the wiper hand's y: the felt's long side along hand x (world y)
        eraser = (
            f'<geom name="eraser_handle" type="box" pos="0 0 {panda.TCP_OFFSET + top / 2 - 0.005}" '
            f'size="0.003 0.01 {top / 2 + 0.005}" rgba="0.15 0.15 0.15 1" {wiper.tool_bits}/>'
            f'<geom name="eraser" type="box" pos="0 0 {panda.TCP_OFFSET + top + ERASER_HALF[2]}" '
            f'size="{panda._fmt(ERASER_HALF)}" rgba="0.2 0.3 0.7 1" {FELT} {wiper.tool_bits}/>'
        )
        return TaskFragment(tools={holder.prefix: board, wiper.prefix: eraser})

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self._board = model.body("board").id
        self._eraser = model.geom("eraser").id
        self._holder_site = model.site("a0_tcp").id

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        hidden = {
            "height_offset": float(rng.uniform(-HEIGHT_OFFSET, HEIGHT_OFFSET)),
            "tilt_x": float(rng.uniform(-TILT, TILT)),
            "tilt_y": float(rng.uniform(-TILT, TILT)),
        }
        return EpisodeParams(
            visible={
                "hold_x": float(rng.uniform(0.46, 0.54)),
                "hold_y": float(rng.uniform(-0.12, -0.08)),
                "hold_z": float(rng.uniform(*HOLD_Z)),
                "start_dx": float(rng.uniform(-0.04, 0.04)),
                "start_dy": float(rng.uniform(-0.02, 0.03)),
            },
            hidden=hidden,
        )

    def apply(self, model, data, params) -> None:
        h = params.hidden
        # Tilts about world x (= hand y) and world y (= hand x); the hand's z
        # points down, so up is -z.
        model.body_pos[self._board] = (
            REACH,
            0.0,
            panda.TCP_OFFSET - BOARD_TOP - h["height_offset"],
        )
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (rot_x(h["tilt_y"]) @ rot_y(-h["tilt_x"])).ravel())
        model.body_quat[self._board] = quat

    def start_pose(self, params) -> StartPose:
        v = params.visible
        holder = np.array([v["hold_x"], v["hold_y"], v["hold_z"]])
        centre = holder + np.array([0.0, REACH, BOARD_TOP])
        wiper = centre + np.array([v["start_dx"], v["start_dy"], ERASER_REACH + 0.08])
        pos = np.stack([self.to_base(ARMS[0], holder), self.to_base(ARMS[1], wiper)])
        return StartPose(pos, np.stack([HAND_ROT, HAND_ROT]), np.array([0.2, 0.0]))

    def objects(self, model, data) -> dict[str, np.ndarray]:
        """The board centre and the strip's end where the cameras put them: the holder's hand with
        the board where a grip normally holds it."""
        site = data.site(self._holder_site)
        rot = site.xmat.reshape(3, 3)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, rot.ravel())
        # the strip's +x end (board sizes differ)
        end = site.xpos + rot @ np.array([REACH, self.path_half, -BOARD_TOP])
        return {
            "board": np.concatenate([site.xpos + rot @ np.array([REACH, 0.0, -BOARD_TOP]), quat]),
            "strip_end": np.concatenate([end, quat]),
        }

    def lowest_contact(self) -> float:
        """The felt on the strip's lowest point: the board held lowest, set low in the
        grip and tilted most."""
        half_x = BOARDS[self.variant][0][1]
        drop = (half_x + ERASER_HALF[1] + CELL_TOLERANCE + ERASER_HALF[0]) * np.sin(TILT)
        return HOLD_Z[0] + BOARD_TOP - HEIGHT_OFFSET - drop + ERASER_REACH

    def reset_progress(self) -> None:
        super().reset_progress()
        self.wiped = np.zeros(N_CELLS, bool)

    def board_frame(self, data) -> tuple[np.ndarray, np.ndarray]:
        """The board's centre on its surface and its axes (columns: along world y, along the
        strip, normal up)."""
        rot = data.xmat[self._board].reshape(3, 3) @ np.diag([1.0, 1.0, -1.0])
        return data.xpos[self._board], rot

    def update(self, model, data, contact_wrench) -> None:
        super().update(model, data, contact_wrench)
        centre, rot = self.board_frame(data)
        # the board pushes the eraser along its normal
        normal_force = float(contact_wrench[1, :3] @ rot[:, 2])
        x, y, _ = rot.T @ (data.geom_xpos[self._eraser] - centre)
        half = self.path_half
        if (
            abs(x) < CELL_TOLERANCE
            and abs(y) < half
            and FORCE_BAND[0] <= normal_force <= FORCE_BAND[1]
        ):
            self.wiped[min(int((y + half) / (2 * half) * N_CELLS), N_CELLS - 1)] = True

    def success(self, model, data) -> bool:
        return bool(self.wiped.mean() >= SUCCESS_FRACTION and not self.damaged())
