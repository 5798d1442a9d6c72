"""Whiteboard wiping: wipe a straight strip across a board with a held eraser.

The board's true height (+-1 cm) and tilt (a few degrees about x and y) are hidden, so an eraser
moved at the seen height either floats above the board or digs into it; only the contact force
tells where the surface is. The strip runs along the board's y axis through its centre and is
split into N_CELLS cells. A cell counts as wiped once the eraser centre passes over it while the
true normal force lies inside FORCE_BAND: a lighter touch leaves ink, a harder one smears and
wears the felt. Success: at least SUCCESS_FRACTION of the cells wiped and the contact force never
above DAMAGE_N, the load at which the board mount or the eraser holder gives way.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN, rot_x, rot_y
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import EpisodeParams, StartPose, Task

BOARD_TOP = 0.05  # nominal board surface above the table, m
BOARD_HALF = (0.09, 0.16, 0.005)
STAND_HALF = (0.05, 0.10, 0.035)  # under the board; its foot stays inside the table
ERASER_HALF = (0.04, 0.02, 0.012)  # felt block, long side across the strip (world x)
ERASER_REACH = 0.03  # felt face below the TCP, m
PATH_HALF = 0.10  # the strip spans board y in [-PATH_HALF, PATH_HALF]
N_CELLS = 10
CELL_TOLERANCE = 0.02  # eraser centre within this of the strip's centre line (board x), m
# Felt: a soft, priority contact (about 1.4 mm of compression at 5 N) spreads the load over the
# face. A rigid box on the board rides on its edges and chatters once friction acts while sliding.
FELT = 'priority="1" solref="0.05 1" solimp="0.1 0.95 0.01" friction="0.3 0.005 0.0001"'
FORCE_BAND = (2.0, 12.0)  # normal force that wipes, N
DAMAGE_N = 30.0
SUCCESS_FRACTION = 0.8
HEIGHT_OFFSET = 0.01  # hidden bound, m
TILT = np.deg2rad(4.0)  # hidden bound about each of x and y, rad


@register
class WhiteboardWiping(Task):
    name = "whiteboard_wiping"
    damage_limit_n = DAMAGE_N
    instruction = "wipe the whiteboard"
    time_limit = 15.0

    def fragment(self) -> TaskFragment:
        world = f'contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}"'
        board = (
            f'<body name="board" pos="0.5 0 {BOARD_TOP}"><geom name="board" type="box" pos="0 0 '
            f'{-BOARD_HALF[2]}" size="{panda._fmt(BOARD_HALF)}" friction="0.3 0.005 0.0001" '
            f'rgba="0.96 0.96 0.98 1" {world}/><geom type="box" pos="0 0 '
            f'{-2 * BOARD_HALF[2] - STAND_HALF[2]}" size="{panda._fmt(STAND_HALF)}" rgba="0.4 0.4 '
            f'0.45 1" {world}/></body>'
        )
        tool = f'contype="{panda.ARM_CONTYPE}" conaffinity="{panda.ARM_CONAFFINITY}"'
        top = ERASER_REACH - 2 * ERASER_HALF[2]  # felt block top below the TCP
        eraser = (  # a thin handle between the closed fingertips, the felt block below them
            f'<geom type="box" pos="0 0 {panda.TCP_OFFSET + top / 2 - 0.005}" size="0.01 0.003 '
            f'{top / 2 + 0.005}" rgba="0.15 0.15 0.15 1" {tool}/><geom name="eraser" type="box" '
            f'pos="0 0 {panda.TCP_OFFSET + top + ERASER_HALF[2]}" '
            f'size="{panda._fmt(ERASER_HALF)}" rgba="0.2 0.3 0.7 1" {FELT} {tool}/>'
        )
        return TaskFragment(worldbody=board, tools={"a0_": eraser})

    def bind(self, model: mujoco.MjModel) -> None:
        self._board = model.body("board").id
        self._eraser = model.geom("eraser").id

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "board_x": float(rng.uniform(0.46, 0.54)),
                "board_y": float(rng.uniform(-0.05, 0.05)),
                "start_dx": float(rng.uniform(-0.05, 0.05)),
                "start_dy": float(rng.uniform(-0.05, 0.05)),
            },
            hidden={
                "height_offset": float(rng.uniform(-HEIGHT_OFFSET, HEIGHT_OFFSET)),
                "tilt_x": float(rng.uniform(-TILT, TILT)),
                "tilt_y": float(rng.uniform(-TILT, TILT)),
            },
        )

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        model.body_pos[self._board] = (v["board_x"], v["board_y"], BOARD_TOP + h["height_offset"])
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (rot_y(h["tilt_y"]) @ rot_x(h["tilt_x"])).ravel())
        model.body_quat[self._board] = quat

    def start_pose(self, params) -> StartPose:
        v = params.visible
        pos = np.array([v["board_x"] + v["start_dx"], v["board_y"] + v["start_dy"], 0.16])
        return StartPose(pos[None], DOWN[None], np.zeros(1))

    def lowest_contact(self) -> float:
        """The felt on the strip's lowest point: the board at its lowest and tilted most (felt
        corners included)."""
        drop = (PATH_HALF + ERASER_HALF[1] + CELL_TOLERANCE + ERASER_HALF[0]) * np.sin(TILT)
        return BOARD_TOP - HEIGHT_OFFSET - drop + ERASER_REACH

    def objects(self, model, data) -> dict[str, np.ndarray]:
        v = self.params.visible
        return {"board": np.array([v["board_x"], v["board_y"], BOARD_TOP, 1.0, 0.0, 0.0, 0.0])}

    def reset_progress(self) -> None:
        super().reset_progress()
        self.wiped = np.zeros(N_CELLS, bool)

    def update(self, model, data, contact_wrench) -> None:
        # The arm base is the world frame here, so the base-frame wrench meets
        # world-frame board poses.
        super().update(model, data, contact_wrench)
        force = contact_wrench[0, :3]
        board_rot = data.xmat[self._board].reshape(3, 3)
        normal_force = float(force @ board_rot[:, 2])
        x, y, _ = board_rot.T @ (data.geom_xpos[self._eraser] - data.xpos[self._board])
        if (
            abs(x) < CELL_TOLERANCE
            and abs(y) < PATH_HALF
            and FORCE_BAND[0] <= normal_force <= FORCE_BAND[1]
        ):
            self.wiped[int((y + PATH_HALF) / (2 * PATH_HALF) * N_CELLS)] = True

    def success(self, model, data) -> bool:
        return bool(
            np.count_nonzero(self.wiped) / N_CELLS >= SUCCESS_FRACTION and not self.damaged()
        )  # the mean
