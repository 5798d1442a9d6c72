"""Plug insertion expert: the holder keeps the socket bar where it was by pushing back against what
it feels; the inserter approaches the seen port, descends until the plug touches, spiral-searches
with a light regulated press when the plug jams on the rim, and pushes home once it drops in
(usb_insertion's script, following the port as the holder's hand moves).

Blind, the holder does not push back (the bar sags by the insertion force over the holder's
stiffness) and the inserter presses at the aimed point to its planned depth: it jams on the rim
whenever the grip offset exceeds the clearance.
"""

from __future__ import annotations

import numpy as np

from sim.controller import ImpedanceGains
from sim.experts import register
from sim.experts.base import DT, move_toward
from sim.experts.bimanual.base import BimanualExpert
from sim.tasks.bimanual.plug_insertion import HAND_ROT, HOLDER_OPENING, PLUG_LENGTH

CONTACT_N = 2.5
INSERT_DEPTH = 0.013
SEARCH_FORCE_N = 3.0
SPIRAL_PITCH = 0.0007
SEARCH_SPEED = 0.010
STIFFNESS = ImpedanceGains().translational
HOLD_TAU = 0.1  # s, low-pass of the holder's felt force


@register("plug_insertion")
class PlugInsertionExpert(BimanualExpert):
    def start(self, obs):
        tcp = self.tcp(obs)
        self.hold = tcp[0].copy()
        self.felt = np.zeros(3)
        self.noise = self.styles[1].pose_noise * np.array([1, 1, 0])
        self.target = tcp[1].copy()
        self.spiral_angle = 0.0

    def policy(self, obs, wrench):
        s = self.styles[1].speed
        # Holder: push back against the felt force so the bar stays where it was.
        self.felt += (wrench[0, :3] - self.felt) * (DT / HOLD_TAU)
        holder = self.hold - self.felt / STIFFNESS
        port = obs["objects"]["socket"][:3]
        aim = port[:2] + self.noise[:2]
        tip_z = self.tcp(obs)[1, 2] - PLUG_LENGTH
        force_up = wrench[1, 2]
        if self.phase in ("start", "pause"):
            self.approach(np.array([*aim, port[2] + PLUG_LENGTH + 0.025]))
        elif self.phase == "descend":
            goal = np.array([*aim, port[2] + PLUG_LENGTH - INSERT_DEPTH])
            near_rim = tip_z < port[2] + 0.008
            self.target, arrived = move_toward(self.target, goal, (0.012 if near_rim else 0.04) * s)
            if force_up > CONTACT_N:
                self.goto("inserted" if tip_z < port[2] - 0.004 else "search")
                self.contact_depth, self.press = (
                    port[2] - self.target[2],
                    (SEARCH_FORCE_N + 1.0) / STIFFNESS,
                )
            elif arrived:
                self.goto("inserted")
        elif self.phase == "search":
            r = max(self._radius(), 0.0003)
            self.spiral_angle += SEARCH_SPEED * s * DT / r
            xy = aim + self._radius() * np.array(
                [np.cos(self.spiral_angle), np.sin(self.spiral_angle)]
            )
            self.press = float(np.clip(self.press + 2e-5 * (SEARCH_FORCE_N - force_up), 0.0, 0.008))
            self.target = np.array([*xy, port[2] - self.contact_depth - self.press])
            if tip_z < port[2] - 0.003:
                self.goto("insert")
        elif self.phase == "insert":
            goal = np.array([*self.target[:2], port[2] + PLUG_LENGTH - INSERT_DEPTH])
            self.target, _ = move_toward(self.target, goal, 0.02 * s)
        return self.command(
            np.stack([holder, self.target]),
            np.stack([HAND_ROT, HAND_ROT]),
            np.array([HOLDER_OPENING, 0.0]),
        )

    def _radius(self) -> float:
        return SPIRAL_PITCH * self.spiral_angle / (2 * np.pi)
