"""Whiteboard wiping expert: hover over the middle of the strip (where the board's tilt does not
change its height), descend until the eraser touches, then stroke to one end of the strip and back
across to the other. Once contact has been felt, an integral force loop moves the commanded height
so the normal force stays at TARGET_N (the height follows the board's unseen offset and slope), and
the eraser tilts toward the measured centre of pressure until its face lies flat on the board.

Without feel (blind) the descent ends at the planned depth below the seen surface, deep enough
to reach the lowest board a sighted operator expects, and the strokes keep that height and a
level eraser.
"""

from __future__ import annotations

import numpy as np

from sim.controller import ImpedanceGains
from sim.env import Command
from sim.experts import register
from sim.experts.base import DT, Expert, move_toward
from sim.geometry import DOWN, rot_x, rot_y
from sim.tasks.whiteboard_wiping import BOARD_TOP, ERASER_REACH, PATH_HALF

CONTACT_N = 1.5  # upward force that means the eraser touches the board
TARGET_N = 5.0  # normal force held while wiping
STIFFNESS = ImpedanceGains().translational
# descent goal below the seen surface: TARGET_N plus a search margin
PLANNED_DEPTH = TARGET_N / STIFFNESS + 0.006
# m/s of height command per N of force error (time constant 1 / (K * gain) = 0.125 s)
FORCE_GAIN = 0.01
HOVER = 0.03  # m above the board
LEAD = 0.015  # the strokes reach this far beyond the strip, m
WIPE_SPEED = 0.06  # m/s along the strip
TILT_GAIN = 4.0  # rad/s of tool tilt per m of centre-of-pressure offset


@register("whiteboard_wiping")
class WhiteboardWipingExpert(Expert):
    def start(self, obs):
        board = obs["objects"]["board"][:3] + self.style.pose_noise * np.array([1, 1, 0])
        self.centre = board[:2].copy()
        self.strokes = [
            board[:2] - np.array([0.0, PATH_HALF + LEAD]),
            board[:2] + np.array([0.0, PATH_HALF + LEAD]),
        ]
        self.target = obs["tcp_pos"][0].copy()
        self.hover = np.array([*self.centre, BOARD_TOP + ERASER_REACH + HOVER])
        self.touched = False
        self.tilt = np.zeros(2)  # estimated board tilt about world x and y, rad
        self._rot, self._rot_tilt = None, None

    def policy(self, obs, wrench):
        s = self.style.speed
        force_up = wrench[0, 2]
        if self.phase in ("start", "pause"):
            self.approach(self.hover)
        elif self.phase == "descend":
            goal = np.array([*self.centre, BOARD_TOP + ERASER_REACH - PLANNED_DEPTH])
            self.target, arrived = move_toward(self.target, goal, 0.02 * s)
            if force_up > CONTACT_N or arrived:
                self.stroke = 0
                self.goto("wipe")
        elif self.phase == "wipe":
            xy, arrived = move_toward(self.target[:2], self.strokes[self.stroke], WIPE_SPEED * s)
            z = self.target[2]
            self.touched |= force_up > CONTACT_N
            if (
                self.touched
            ):  # regulate the felt force: press deeper when it fades, back off when it grows
                z += FORCE_GAIN * (force_up - TARGET_N) * DT
                align_tilt(self.tilt, wrench[0])
            self.target = np.array([*xy, z])
            if arrived:
                self.stroke += 1
                if self.stroke == len(self.strokes):
                    self.goto("lift")
        elif self.phase == "lift":
            self.target, _ = move_toward(
                self.target, np.array([*self.target[:2], self.hover[2]]), 0.05 * s
            )
        tilt = self.tilt.tobytes()
        if tilt != self._rot_tilt:  # the eraser's rotation, rebuilt when its tilt changed
            self._rot, self._rot_tilt = rot_y(self.tilt[1]) @ rot_x(self.tilt[0]) @ DOWN, tilt
        return Command.single(self.target, self._rot, 0.0)


def align_tilt(tilt: np.ndarray, wrench: np.ndarray) -> None:
    """Tilt (2,) the eraser, in place, toward the felt centre of pressure until its face lies flat
    on the board (wrench (6,) in the base frame; nothing without contact)."""
    fx, fy, fz, tx, ty, _ = wrench
    if fz < CONTACT_N:
        return
    # Moment about the TCP of a force at the felt face (x, y, -ERASER_REACH) relative to it.
    x = -(ty + ERASER_REACH * fx) / fz
    y = (tx - ERASER_REACH * fy) / fz
    tilt += TILT_GAIN * np.array([y, -x]) * DT
