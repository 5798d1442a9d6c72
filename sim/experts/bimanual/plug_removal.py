"""Plug removal expert: the holder lowers its pad onto the seen strip until it feels the touch and
then presses as hard as the plug resists the pull (what the pulling hand feels) plus a light
preload; the puller opens around the seen plug, closes on it, waits for the holder
and pulls straight up.

Blind, the pad presses to a planned depth into the seen strip (a nominal hold-down force) whatever
the plug does: a plug held tighter than the strip's weight and that force lifts the strip with it.
"""

from __future__ import annotations

import numpy as np

from sim.controller import ImpedanceGains
from sim.experts import register
from sim.experts.base import DT, move_toward
from sim.experts.bimanual.base import BimanualExpert
from sim.tasks.bimanual.plug_removal import (
    GRIP_DEPTH,
    GRIP_OPENING,
    HAND_ROT,
    HOLD_Y,
    LIFTED,
    PAD_DROP,
)

STIFFNESS = ImpedanceGains().translational
CONTACT_N = 1.5
PRELOAD_N = 2.0
NOMINAL_HOLD_N = 5.0  # blind: the press a planned depth gives on the seen strip
FORCE_TAU = 0.03
HOLD_GAIN = 0.002
HOLD_TRIM = 0.003
PULL_SPEED = 0.02
CLOSE_S = 0.5  # time to close the fingers on the plug


@register("plug_removal")
class PlugRemovalExpert(BimanualExpert):
    def start(self, obs):
        tcp = self.tcp(obs)
        strip = obs["objects"]["strip"][:3] + self.styles[0].pose_noise * np.array([1, 1, 0])
        plug = obs["objects"]["plug"][:3] + self.styles[1].pose_noise * np.array([1, 1, 0])
        self.hold_target, self.target = tcp[0].copy(), tcp[1].copy()
        self.spot = np.array([strip[0], strip[1] + HOLD_Y, strip[2] + PAD_DROP])
        self.grip = np.array([plug[0], plug[1], plug[2] - GRIP_DEPTH])
        self.holder, self.holder_time, self.touched = "approach", 0.0, False
        # filtered: the holder's press (N, > 0) and the plug's resistance to the pull
        self.felt = np.zeros(2)
        self.trim = 0.0
        self.opening = GRIP_OPENING

    def policy(self, obs, wrench):
        self.felt += (np.array([wrench[0, 2], -wrench[1, 2]]) - self.felt) * (DT / FORCE_TAU)
        self._hold()
        s = self.styles[1].speed
        if self.phase in ("start", "pause"):
            self.approach(self.grip + np.array([0.0, 0.0, 0.04]))
        elif self.phase == "descend":
            self.target, arrived = move_toward(self.target, self.grip, 0.04 * s)
            if arrived:
                self.goto("close")
        elif self.phase == "close":
            self.opening = GRIP_OPENING * max(0.0, 1.0 - self.phase_time / CLOSE_S)
            if self.phase_time > CLOSE_S + 0.2 and self.holder == "hold" and self.holder_time > 0.3:
                self.goto("pull")
        elif self.phase == "pull":
            goal = self.grip + np.array([0.0, 0.0, LIFTED + 0.02])
            self.target, arrived = move_toward(self.target, goal, PULL_SPEED * s)
            if arrived:
                self.goto("done")
        return self.command(
            np.stack([self.hold_target, self.target]),
            np.stack([HAND_ROT, HAND_ROT]),
            np.array([0.0, self.opening]),
        )

    def _hold(self) -> None:
        s = self.styles[0].speed
        self.holder_time += DT
        press, resistance = self.felt
        if self.holder == "approach":
            self.hold_target, arrived = move_toward(
                self.hold_target, self.spot + np.array([0.0, 0.0, 0.03]), 0.1 * s
            )
            if arrived and self.holder_time > self.styles[0].pause:
                self.holder, self.holder_time = "press", 0.0
        elif self.holder == "press":
            goal = self.spot - np.array([0.0, 0.0, NOMINAL_HOLD_N / STIFFNESS])
            self.hold_target, arrived = move_toward(self.hold_target, goal, 0.02 * s)
            if press > CONTACT_N or arrived:
                self.contact_z = self.hold_target[2] + (
                    press / STIFFNESS if press > CONTACT_N else 0.0
                )
                self.holder, self.holder_time, self.touched = "hold", 0.0, press > CONTACT_N
        elif self.holder == "hold" and self.touched:
            wanted = PRELOAD_N + max(0.0, resistance)
            self.trim = float(
                np.clip(self.trim + HOLD_GAIN * (wanted - press) * DT, -HOLD_TRIM, HOLD_TRIM)
            )
            self.hold_target[2] = self.contact_z - wanted / STIFFNESS - self.trim
