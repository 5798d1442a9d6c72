"""USB insertion expert: approach the seen port, descend until contact, spiral-search while pressing
lightly when the plug jams on the rim, then push home once it drops in."""

from __future__ import annotations

import numpy as np

from sim.env import Command
from sim.experts import register
from sim.experts.base import DT, Expert, move_toward
from sim.geometry import DOWN, clip
from sim.tasks.usb_insertion import PLUG_LENGTH, SOCKET_TOP

CONTACT_N = 2.5  # upward force that means the plug touches something
# plug tip below the rim at the end (success needs 10 mm; the floor is at 15 mm)
INSERT_DEPTH = 0.013
SEARCH_FORCE_N = 3.0  # contact force held while searching
SPIRAL_PITCH = 0.0007  # m per revolution
SEARCH_SPEED = 0.010  # m/s along the spiral


@register("usb_insertion")
class UsbInsertionExpert(Expert):
    def start(self, obs):
        socket = obs["objects"]["socket"][:3] + self.style.pose_noise * np.array([1, 1, 0])
        self.aim = socket[:2].copy()
        self.target = obs["tcp_pos"][0].copy()
        self.hover = np.array([*self.aim, SOCKET_TOP + PLUG_LENGTH + 0.025])
        self.spiral_angle = 0.0

    def policy(self, obs, wrench):
        s = self.style.speed
        tcp = obs["tcp_pos"][0]
        force_up = wrench[0, 2]
        tip_z = tcp[2] - PLUG_LENGTH
        if self.phase in ("start", "pause"):
            self.approach(self.hover)
        elif self.phase == "descend":
            goal = np.array([*self.aim, SOCKET_TOP + PLUG_LENGTH - INSERT_DEPTH])
            near_rim = tip_z < SOCKET_TOP + 0.008  # slow down for the touch, as a person would
            self.target, arrived = move_toward(self.target, goal, (0.012 if near_rim else 0.04) * s)
            if force_up > CONTACT_N:
                self.goto("inserted" if tip_z < SOCKET_TOP - 0.004 else "search")
                self.contact_z, self.press = tcp[2], (SEARCH_FORCE_N + 1.0) / 800.0
            elif arrived:
                self.goto("inserted")
        elif self.phase == "search":
            r = max(self._radius(), 0.0003)
            self.spiral_angle += SEARCH_SPEED * s * DT / r
            xy = self.aim + self._radius() * np.array(
                [np.cos(self.spiral_angle), np.sin(self.spiral_angle)]
            )
            # Regulate a light contact force: press deeper when it fades, back off when it grows.
            self.press = float(clip(self.press + 2e-5 * (SEARCH_FORCE_N - force_up), 0.0, 0.008))
            self.target = np.array([*xy, self.contact_z - self.press])
            if tip_z < SOCKET_TOP - 0.003:
                self.goto("insert")
        elif self.phase == "insert":  # push home, stopping short of the socket floor
            goal = np.array([*tcp[:2], SOCKET_TOP + PLUG_LENGTH - INSERT_DEPTH])
            self.target, _ = move_toward(self.target, goal, 0.02 * s)
        return Command.single(self.target, DOWN, 0.0)

    def _radius(self) -> float:
        return SPIRAL_PITCH * self.spiral_angle / (2 * np.pi)
