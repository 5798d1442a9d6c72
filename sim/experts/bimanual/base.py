"""Bimanual experts: one operator driving both arms, each arm with its own seeded human variability.

The expert works in world coordinates and converts to each arm's base frame when it commands
(the platform's bases have yaw 0, so only the base position differs). It sees the coarse object
poses and both arms' proprioception, and feels both arms' estimated wrenches; `blind` zeroes both.
"""

from __future__ import annotations

import numpy as np

from sim.env import Command
from sim.experts.base import Expert, HumanStyle
from sim.tasks.bimanual.base import ARMS

BASES = np.array([m.pos for m in ARMS], float)  # (2, 3) world positions of the arm bases


class BimanualExpert(Expert):
    """`self.style` drives arm a0_, `self.styles[1]` arm a1_ (drawn after it from the same
    seeded generator)."""

    def reset(self, obs: dict) -> None:
        self.style = HumanStyle.sample(self.rng)
        self.styles = (self.style, HumanStyle.sample(self.rng))
        self.phase, self.phase_time = "start", 0.0
        self.start(obs)

    @staticmethod
    def tcp(obs: dict) -> np.ndarray:
        """(2, 3) world TCP positions."""
        return np.asarray(obs["tcp_pos"]) + BASES

    @staticmethod
    def command(pos_world: np.ndarray, rot: np.ndarray, gripper) -> Command:
        return Command(
            np.asarray(pos_world, float) - BASES, np.asarray(rot, float), np.asarray(gripper, float)
        )
