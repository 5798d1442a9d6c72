"""Button pressing expert: hover over the seen button, descend until the fingertips touch the cap,
press deeper with force feedback until the force shows the hard stop (the spring alone never
pushes back that hard), hold briefly, then lift off.

Without feel (blind) the descent runs to the depth that would press a nominal button to its stop:
the nominal travel plus the arm's compliance under the nominal spring force.
"""

from __future__ import annotations

import numpy as np

from sim.controller import ImpedanceGains
from sim.env import Command
from sim.experts import register
from sim.experts.base import Expert, move_toward
from sim.geometry import DOWN
from sim.tasks.button_pressing import CAP_TOP, NOMINAL_CLICK, NOMINAL_STIFFNESS, OVERTRAVEL, PRELOAD

CONTACT_N = 1.5  # upward force that means the fingertips touch the cap
# above the stiffest spring at the stop (2100 N/m * 5.5 mm = 11.6 N): the cap has bottomed out
STOP_N = 14.0
HOVER = 0.03  # m above the cap top
FINGERTIP = 0.004  # the closed fingertips reach this far below the TCP, m
NOMINAL_STOP = NOMINAL_CLICK + OVERTRAVEL
NOMINAL_PRESS = (
    NOMINAL_STOP + NOMINAL_STIFFNESS * (NOMINAL_STOP + PRELOAD) / ImpedanceGains().translational
)
MAX_PRESS = 0.03  # deepest command below the contact point
HOLD_S = 0.3


@register("button_pressing")
class ButtonPressingExpert(Expert):
    def start(self, obs):
        button = obs["objects"]["button"][:3] + self.style.pose_noise * np.array([1, 1, 0])
        self.aim = button[:2].copy()
        self.target = obs["tcp_pos"][0].copy()
        self.hover = np.array([*self.aim, CAP_TOP + FINGERTIP + HOVER])

    def policy(self, obs, wrench):
        s = self.style.speed
        force_up = wrench[0, 2]
        if self.phase in ("start", "pause"):
            self.approach(self.hover)
        elif self.phase in (
            "descend",
            "dwell",
        ):  # dwell: at the planned depth without feeling the cap yet
            goal = np.array([*self.aim, CAP_TOP + FINGERTIP - NOMINAL_PRESS])
            self.target, arrived = move_toward(self.target, goal, 0.03 * s)
            if force_up > CONTACT_N:
                self.contact_z = obs["tcp_pos"][0, 2]
                self.goto("press")
            elif self.phase == "descend" and arrived:
                self.goto("dwell")
            elif self.phase == "dwell" and self.phase_time >= HOLD_S:
                self.goto("retract")
        elif self.phase == "press":
            goal = np.array([*self.aim, self.contact_z - MAX_PRESS])
            self.target, arrived = move_toward(self.target, goal, 0.02 * s)
            if force_up > STOP_N or arrived:
                self.goto("hold")
        elif self.phase == "hold":
            if self.phase_time >= HOLD_S:
                self.goto("retract")
        elif self.phase == "retract":
            self.target, arrived = move_toward(self.target, self.hover, 0.05 * s)
            if arrived:
                self.goto("done")
        return Command.single(self.target, DOWN, 0.0)
