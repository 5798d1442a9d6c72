"""Cabinet opening expert: hover over the seen handle, lower the open fingers around the bar, pull
until the rear finger hooks it, then pull the door open along an arc while steering by feel.

The arc starts as the nominal one (the hinge where a standard cabinet has it). While pulling, the
sideways force from the handle says where the true arc goes: the door drags the hand toward its
hinge when the arc is tighter than planned and away from it when it is wider. The expert turns
and shifts its pull in the direction of that force, so its path converges to the true arc and
the bar stays on the fingertip. Blind, the lateral force reads zero and the hand follows the
nominal arc, sliding along the bar until it slips off when the hinge is far from nominal.
"""

from __future__ import annotations

import numpy as np

from sim import panda
from sim.env import Command
from sim.experts import register
from sim.experts.base import DT, Expert, move_toward
from sim.geometry import DOWN, clip, norm, rot_z
from sim.tasks.cabinet_opening import (
    BAR_RADIUS,
    DOOR_THICKNESS,
    DOOR_TOP,
    GRASP_OPENING,
    RADIUS,
    STANDOFF,
)

# TCP to each finger pad's inner face, m
INNER_HALF_GAP = 0.003 + panda.FINGER_TRAVEL * GRASP_OPENING
HOOK_Z = DOOR_TOP - 0.031  # TCP height with the palm just above the door top
HOVER_Z = DOOR_TOP + 0.05
PRELOAD = 0.006  # m the engage target goes past the nominal contact
CONTACT_N = 1.5  # resisting force that means the rear finger bears on the bar
PULL_SPEED = 0.05  # m/s along the arc
TURN_GAIN = 0.06  # rad/s of extra turn per N of lateral force
SHIFT_GAIN = 0.004  # m/s of sideways shift per N of lateral force
FORCE_TAU = 0.08  # s, low-pass of the measured force
STOP_ANGLE = np.deg2rad(80.0)  # believed opening at which the hand lets go
TURN_RATE = 1.0  # rad/s, fastest yaw of the hand toward the pull direction


@register("cabinet_opening")
class CabinetOpeningExpert(Expert):
    def start(self, obs):
        handle = obs["objects"]["handle"][:3] + self.style.pose_noise * np.array([1, 1, 0])
        self.bar = handle[:2].copy()
        # Nominal hinge axis: at the door's back face, RADIUS along the door from the handle.
        self.hinge = np.array([handle[0] + STANDOFF + DOOR_THICKNESS, handle[1] + RADIUS])
        self.target = obs["tcp_pos"][0].copy()
        self.heading = np.pi  # pull direction (yaw of the horizontal unit vector), initially -x
        self.yaw = np.pi  # the hand's yaw follows the heading at a human rate
        self.force = np.zeros(2)
        self._rot, self._rot_yaw = None, None

    def policy(self, obs, wrench):
        s = self.style.speed
        self.force += (wrench[0, :2] - self.force) * (DT / FORCE_TAU)
        pull = np.array([np.cos(self.heading), np.sin(self.heading)])
        resisting = -float(self.force @ pull)
        if self.phase in ("start", "pause"):
            self.approach(np.array([*self.bar, HOVER_Z]))
        elif self.phase == "descend":
            self.target, arrived = move_toward(self.target, np.array([*self.bar, HOOK_Z]), 0.05 * s)
            if arrived:
                self.goto("engage")
        elif self.phase == "engage":
            contact_x = self.bar[0] - (INNER_HALF_GAP - BAR_RADIUS) - PRELOAD
            self.target, arrived = move_toward(
                self.target, np.array([contact_x, self.bar[1], HOOK_Z]), 0.02 * s
            )
            if arrived or resisting > CONTACT_N:
                self._start_arc()
        elif self.phase == "pull":
            self._pull(PULL_SPEED * s)
            if self.start_heading - self.heading >= STOP_ANGLE:
                self.release = np.array([*(self.target[:2] - 0.01 * pull), HOVER_Z])
                self.goto("release")
        elif self.phase == "release":  # ease off the bar and lift the fingers clear above it
            self.target, arrived = move_toward(self.target, self.release, 0.05 * s)
            if arrived:
                self.goto("done")
        self.yaw += clip(self.heading - self.yaw, -TURN_RATE * DT, TURN_RATE * DT)
        if self.yaw != self._rot_yaw:  # the hand's rotation, rebuilt when its yaw changed
            self._rot, self._rot_yaw = rot_z(self.yaw - np.pi / 2) @ DOWN, self.yaw
        return Command.single(self.target, self._rot, GRASP_OPENING)

    def _start_arc(self) -> None:
        """Aim the pull along the tangent of the nominal arc through the current target."""
        radial = self.target[:2] - self.hinge
        self.radius = norm(radial)
        self.heading = self.start_heading = float(np.arctan2(-radial[0], radial[1]))
        self.goto("pull")

    def _pull(self, speed: float) -> None:
        """One tick along the arc; the lateral force (toward the hinge > 0) bends
        and shifts the path."""
        pull = np.array([np.cos(self.heading), np.sin(self.heading)])
        inward = np.array([np.sin(self.heading), -np.cos(self.heading)])
        lateral = float(self.force @ inward)
        self.heading -= (speed / self.radius + TURN_GAIN * lateral) * DT
        self.target[:2] += (speed * pull + SHIFT_GAIN * lateral * inward) * DT
