"""Drawer opening expert: the brace hand moves its pad onto the seen cabinet front until it feels
the touch, then presses as hard as the drawer resists the pull (what the pulling hand feels) plus a
light preload, so the cabinet feels no net push either way; the pulling hand lowers its peg behind
the handle bar, waits for the brace and pulls the drawer straight out.

Blind, the pad presses to a planned depth past the seen front (a nominal brace force, off by the
hidden front offset) and keeps it whatever the drawer does: a light cabinet is shoved, a stiff
drawer drags the cabinet along.
"""

from __future__ import annotations

import numpy as np

from sim.controller import ImpedanceGains
from sim.experts import register
from sim.experts.base import DT, move_toward
from sim.experts.bimanual.base import BimanualExpert
from sim.tasks.bimanual.drawer_opening import (
    BAR_RADIUS,
    BAR_Z,
    BRACE_Y,
    BRACE_Z,
    HAND_ROT,
    PAD_DROP,
    PAD_REACH,
    PEG_DROP,
    STANDOFF,
    SUCCESS_OPEN,
)

STIFFNESS = ImpedanceGains().translational
CONTACT_N = 1.5  # felt press that means the pad touches the front
PRELOAD_N = 1.0  # brace force before and beyond what the drawer resists
NOMINAL_BRACE_N = 5.0  # blind: the brace force a press to the planned depth gives on the seen front
FORCE_TAU = 0.03  # s, low-pass of the felt forces
BRACE_GAIN = 0.002  # m/s of brace correction per N of force error
BRACE_TRIM = 0.003  # bound of that correction, m
PULL_SPEED = 0.03  # m/s
OVERPULL = 0.025  # the pull aims this far past the success opening, m


@register("drawer_opening")
class DrawerOpeningExpert(BimanualExpert):
    def start(self, obs):
        tcp = self.tcp(obs)
        front = obs["objects"]["cabinet"][:3] + self.styles[0].pose_noise * np.array([1, 1, 0])
        handle = obs["objects"]["handle"][:3] + self.styles[1].pose_noise * np.array([1, 1, 0])
        self.brace_target, self.target = tcp[0].copy(), tcp[1].copy()
        self.brace_spot = np.array([front[0] - PAD_REACH, front[1] + BRACE_Y, BRACE_Z + PAD_DROP])
        self.gap = np.array(
            [handle[0] + (BAR_RADIUS + STANDOFF) / 2, handle[1], BAR_Z + PEG_DROP - 0.012]
        )
        self.brace, self.brace_time = "approach", 0.0
        # filtered: the brace's press (N, > 0) and the drawer's resistance to the pull
        self.felt = np.zeros(2)
        self.trim = 0.0

    def policy(self, obs, wrench):
        self.felt += (np.array([-wrench[0, 0], wrench[1, 0]]) - self.felt) * (DT / FORCE_TAU)
        self._brace()
        s = self.styles[1].speed
        if self.phase in ("start", "pause"):
            self.approach(self.gap + np.array([0.0, 0.0, 0.04]))
        elif self.phase == "descend":
            self.target, arrived = move_toward(self.target, self.gap, 0.04 * s)
            if arrived and self.brace == "hold" and self.brace_time > 0.3:
                self.goto("pull")
        elif self.phase == "pull":
            goal = np.array([self.gap[0] - SUCCESS_OPEN - OVERPULL, *self.gap[1:]])
            self.target, arrived = move_toward(self.target, goal, PULL_SPEED * s)
            if arrived:
                self.goto("done")
        return self.command(
            np.stack([self.brace_target, self.target]), np.stack([HAND_ROT, HAND_ROT]), np.zeros(2)
        )

    def _brace(self) -> None:
        s = self.styles[0].speed
        self.brace_time += DT
        press, resistance = self.felt
        if self.brace == "approach":
            hover = self.brace_spot - np.array([0.03, 0.0, 0.0])
            self.brace_target, arrived = move_toward(self.brace_target, hover, 0.1 * s)
            if arrived and self.brace_time > self.styles[0].pause:
                self.brace, self.brace_time = "press", 0.0
        elif self.brace == "press":  # toward the planned depth until the touch is felt
            goal = self.brace_spot + np.array([NOMINAL_BRACE_N / STIFFNESS, 0.0, 0.0])
            self.brace_target, arrived = move_toward(self.brace_target, goal, 0.02 * s)
            if press > CONTACT_N or arrived:
                self.contact_x = self.brace_target[0] - (
                    press / STIFFNESS if press > CONTACT_N else 0.0
                )
                self.brace, self.brace_time = "hold", 0.0
                self.touched = press > CONTACT_N
        elif (
            self.brace == "hold" and self.touched
        ):  # press with what the drawer resists, plus the preload
            wanted = PRELOAD_N + max(0.0, resistance)
            self.trim = float(
                np.clip(self.trim + BRACE_GAIN * (wanted - press) * DT, -BRACE_TRIM, BRACE_TRIM)
            )
            self.brace_target[0] = self.contact_x + wanted / STIFFNESS + self.trim
