"""Bimanual whiteboard wiping expert: the holder keeps the board where it was by pushing back
against the force and moment it feels; the wiper runs whiteboard_wiping's script on the seen board:
hover over the middle of the strip, descend until the eraser touches, stroke to one end and back
across to the other, holding TARGET_N with an integral force loop and tilting the eraser flat by the
felt centre of pressure.

Blind, the holder lets the board sag and tip under the press, and the wiper descends to its planned
depth below the seen surface and strokes level at that height.
"""

from __future__ import annotations

import numpy as np

from sim.controller import ImpedanceGains
from sim.experts import register
from sim.experts.base import DT, move_toward
from sim.experts.bimanual.base import BimanualExpert
from sim.experts.whiteboard_wiping import (
    CONTACT_N,
    FORCE_GAIN,
    HOVER,
    LEAD,
    PLANNED_DEPTH,
    TARGET_N,
    align_tilt,
)
from sim.geometry import rot_x, rot_y, rotvec_to_matrix
from sim.tasks.bimanual.bimanual_whiteboard_wiping import HAND_ROT
from sim.tasks.whiteboard_wiping import ERASER_REACH

GAINS = ImpedanceGains()
HOLD_TAU = 0.1  # s, low-pass of the holder's felt wrench
WIPE_SPEED = 0.05  # m/s along the strip


@register("bimanual_whiteboard_wiping")
class BimanualWhiteboardWipingExpert(BimanualExpert):
    def start(self, obs):
        tcp = self.tcp(obs)
        self.hold = tcp[0].copy()
        self.felt = np.zeros(6)
        board = obs["objects"]["board"][:3] + self.styles[1].pose_noise * np.array([1, 1, 0])
        self.centre = board.copy()
        # the seen strip's half length
        self.half = float(obs["objects"]["strip_end"][0] - obs["objects"]["board"][0])
        self.target = tcp[1].copy()
        self.touched = False
        self.tilt = np.zeros(2)

    def policy(self, obs, wrench):
        # Holder: cancel the felt force and moment so the board stays where it was.
        self.felt += (wrench[0] - self.felt) * (DT / HOLD_TAU)
        holder = self.hold - self.felt[:3] / GAINS.translational
        holder_rot = rotvec_to_matrix(-self.felt[3:] / GAINS.rotational) @ HAND_ROT
        s = self.styles[1].speed
        half = self.half
        strokes = [
            self.centre[:2] - np.array([half + LEAD, 0.0]),
            self.centre[:2] + np.array([half + LEAD, 0.0]),
        ]
        force_up = wrench[1, 2]
        if self.phase in ("start", "pause"):
            self.approach(np.array([*self.centre[:2], self.centre[2] + ERASER_REACH + HOVER]))
        elif self.phase == "descend":
            goal = np.array([*self.centre[:2], self.centre[2] + ERASER_REACH - PLANNED_DEPTH])
            self.target, arrived = move_toward(self.target, goal, 0.02 * s)
            if force_up > CONTACT_N or arrived:
                self.stroke = 0
                self.goto("wipe")
        elif self.phase == "wipe":
            xy, arrived = move_toward(self.target[:2], strokes[self.stroke], WIPE_SPEED * s)
            z = self.target[2]
            self.touched |= force_up > CONTACT_N
            if self.touched:
                z += FORCE_GAIN * (force_up - TARGET_N) * DT
                align_tilt(self.tilt, wrench[1])
            self.target = np.array([*xy, z])
            if arrived:
                self.stroke += 1
                if self.stroke == len(strokes):
                    self.goto("lift")
        elif self.phase == "lift":
            goal = np.array([*self.target[:2], self.centre[2] + ERASER_REACH + HOVER])
            self.target, _ = move_toward(self.target, goal, 0.05 * s)
        wiper_rot = rot_y(self.tilt[1]) @ rot_x(self.tilt[0]) @ HAND_ROT
        return self.command(
            np.stack([holder, self.target]), np.stack([holder_rot, wiper_rot]), np.array([0.2, 0.0])
        )
